"""The paper's reported numbers (`paper/fltp-dr-paper.tex`) for the cells of each study, so that a report can set
its table beside them. The paper's values come from real Argoverse, 100 clients and up to 250 rounds (HPNet in the
selection table and the FLTP-DR panels of 'Consolidated', HiVT in 'Performance on Argoverse Validation Set'):
compare the change relative to the reference cell, not the values.

Where the small size scales a setting down, a cell maps to the paper row of the same role: uncertainty's
f2 = 0.3 / 0.6 (small; f2 = 0.15 would give k2 = k1 at 10 clients) to the paper's 0.15 / 0.30; ν by its share
of k1: ν = 0 / 1 / 3 of k1 = 3 to the paper's ν = 0 / 10 / 30 of 30 (ν = 2 of 3 has no paper row; the paper's
ν = 15, half of k1, has no small counterpart). The same small run can sit beside two paper rows: f1-0.3 (ν = 1)
beside Panel B's 30 % row, whose ν is 15, and nu-1 beside Panel C's ν = 10."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperRow:
    """One row of a paper table: the setting as the paper names it, its metrics (m, m, fraction), the table."""

    setting: str
    minADE: float
    minFDE: float
    MR: float
    table: str = ""


_SEL = "Table 'Performance comparison across selection methods' (HPNet, f1 = 30 %)"
_SELECTION = {
    f"{cell}/alpha{a}": PaperRow(f"{name}, α = {a}", *values, _SEL)
    for a, rows in (
        ("0.1", ((0.754, 1.310, 0.121), (0.703, 1.080, 0.115), (0.712, 1.140, 0.101), (0.691, 1.010, 0.103),
                 (0.669, 0.910, 0.101))),
        ("0.5", ((0.722, 1.210, 0.121), (0.703, 1.080, 0.112), (0.712, 1.140, 0.118), (0.701, 1.010, 0.102),
                 (0.682, 0.891, 0.096))),
        ("1", ((0.701, 1.121, 0.103), (0.703, 1.080, 0.115), (0.704, 1.140, 0.101), (0.703, 1.007, 0.097),
               (0.698, 0.901, 0.093))),
    )
    for (cell, name), values in zip(
        (("random", "Random"), ("high-loss", "High Loss"), ("fltp-nll", "FLTP-NLL"),
         ("high-rank-random", "High Rank + Random"), ("fltp-dr", "FLTP-DR")), rows)
}

_VAL = "Table 'Performance on Argoverse Validation Set' (HiVT, f1 = 0.1)"
_FLTP_250 = PaperRow("FLTP, round 250", 0.731, 1.126, 0.115, _VAL)
_FL_VS_LOCAL = {
    "fltp": _FLTP_250,
    "centralized": PaperRow("Centralized HiVT", 0.685, 1.028, 0.104, _VAL),
    "client0-without-fl": PaperRow("Client 0 w/o FL, round 250", 1.059, 1.896, 0.245, _VAL),
}
_UNCERTAINTY = {  # paper f2 -> metrics at round 250
    ("fltp-nll", "0.15"): (0.733, 1.135, 0.116), ("fltp-au", "0.15"): (0.729, 1.126, 0.116),
    ("fltp-nll", "0.30"): (0.737, 1.137, 0.114), ("fltp-au", "0.30"): (0.730, 1.130, 0.115),
}
_CONSOLIDATED = "Table 'Consolidated'"
_MIXTURE = {
    f"mix-{h}-{m}-{e}": PaperRow(f"Mix({h}, {m}, {e})", *values, f"{_CONSOLIDATED}, Panel A")
    for (h, m, e), values in (
        (("0.75", "0", "0.25"), (0.698, 1.098, 0.115)), (("0.75", "0.25", "0"), (0.697, 1.096, 0.114)),
        (("0.5", "0", "0.5"), (0.721, 1.110, 0.118)), (("0.5", "0.5", "0"), (0.710, 1.097, 0.114)),
        (("0.25", "0", "0.75"), (0.738, 1.210, 0.119)), (("0.25", "0.75", "0"), (0.721, 1.118, 0.115)),
    )
}
_F1 = {f"f1-{f}": PaperRow(f"f1 = {pct} %", *values, f"{_CONSOLIDATED}, Panel B")
       for f, pct, values in (("0.1", 10, (0.728, 1.230, 0.123)), ("0.2", 20, (0.715, 1.120, 0.103)),
                              ("0.3", 30, (0.682, 0.891, 0.096)))}
_NU_PAPER = {0: (0.693, 1.110, 0.114), 10: (0.690, 0.898, 0.099), 15: (0.682, 0.891, 0.096), 30: (0.703, 1.080, 0.112)}


def paper_rows(study: str, size: str) -> dict[str, PaperRow]:
    """cell name -> the paper row it corresponds to, for `study` at `size` ({} when the paper reports none)."""
    if study == "selection":
        return dict(_SELECTION)
    if study == "fl-vs-local":
        return dict(_FL_VS_LOCAL)
    if study == "uncertainty":
        f2s = ("0.15", "0.30") if size == "paper" else ("0.3", "0.6")
        out = {"fltp": _FLTP_250}
        for ours, theirs in zip(f2s, ("0.15", "0.30")):
            for method, name in (("fltp-nll", "FLTP-NLL"), ("fltp-au", "FLTP-AU")):
                cell = f"{method}/f2-{float(ours):g}"
                out[cell] = PaperRow(f"{name} (f2 = {theirs}), round 250", *_UNCERTAINTY[(method, theirs)], _VAL)
        return out
    if study in ("mixture", "mixture-fixed"):
        return dict(_MIXTURE)
    if study == "f1":
        return dict(_F1)
    if study == "nu":
        ours = {0: 0, 10: 10, 15: 15, 30: 30} if size == "paper" else {0: 0, 1: 10, 3: 30}
        return {f"nu-{n}": PaperRow(f"ν = {p} of 30", *_NU_PAPER[p], f"{_CONSOLIDATED}, Panel C")
                for n, p in ours.items()}
    return {}
