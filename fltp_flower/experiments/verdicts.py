"""The verdict table that opens docs/results.md (issue 26): per comparison of study `decisive`'s registered
family, the paper's difference, what size `small` showed (study `selection` at α = 0.1, not registered), what
the registered size showed, and the registered verdict. Differences are contender − reference of the registered
outcome (minFDE at the final round, m); lower is better, so the paper's direction is negative.

Only the registered seeds count at the registered size: the pilot's (`PILOT_SEEDS`) never do."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from fltp_flower.data.files import atomic_write_text
from fltp_flower.experiments import registered as reg
from fltp_flower.experiments.paper import paper_rows
from fltp_flower.experiments.results import delta_text, final_results, markdown_table, outcome_diffs
from fltp_flower.experiments.studies import PILOT_SEEDS, STUDIES

NAMES = {"fltp-dr": "FLTP-DR", "high-loss": "High Loss", "random": "Random"}
SMALL_GROUP = "alpha0.1"  # the `selection` cells at small that match the registered comparisons (α = 0.1)
BEGIN, END = "<!-- verdicts: begin -->", "<!-- verdicts: end -->"  # the block of docs/results.md this rebuilds


def _paper(contender: str, reference: str) -> str:
    """The paper's difference (its selection table at α = 0.1, HPNet) as "-0.400 m (-31%)"."""
    rows = paper_rows("selection", "small")
    a, b = (getattr(rows[f"{c}/{SMALL_GROUP}"], reg.OUTCOME) for c in (contender, reference))
    return f"{a - b:+.3f} m ({(a - b) / b:+.0%})"


def verdict_rows(family: Sequence[tuple[str, str]], small: pd.DataFrame, fleet: pd.DataFrame,
                 fleet_size: str = "fleet") -> pd.DataFrame:
    """One row per (contender, reference) of `family`: the claim, the paper's difference, small's and the
    registered size's paired difference "mean [95 % interval]" with their seeds, and the registered verdict
    (Holm over the comparisons that have runs; "not run" where the registered size has none).
    small, fleet: final-round rows (cell, seed, minFDE, ...) of `selection` at small and `decisive` at fleet."""
    diffs = {(c, r): outcome_diffs(fleet, c, r) for c, r in family}
    ran = {k: d for k, d in diffs.items() if d.size}
    verdicts = {}
    if ran:
        rows = reg.registered_rows({f"{c} − {r}": d.tolist() for (c, r), d in ran.items()})
        verdicts = {k: row["verdict"] for k, row in zip(ran, rows, strict=True)}
    out = []
    for c, r in family:
        d_small = outcome_diffs(small, f"{c}/{SMALL_GROUP}", f"{r}/{SMALL_GROUP}")
        out.append({"claim": f"{NAMES[c]} beats {NAMES[r]}",
                    f"paper Δ{reg.OUTCOME}": _paper(c, r),
                    f"small Δ{reg.OUTCOME} (not registered)": f"{delta_text(d_small)} ({d_small.size} seeds)",
                    f"{fleet_size} Δ{reg.OUTCOME}": (f"{delta_text(diffs[(c, r)])} ({diffs[(c, r)].size} seeds)"
                                                     if diffs[(c, r)].size else "not run"),
                    "verdict": verdicts.get((c, r), "— (no registered run yet)")})
    return pd.DataFrame(out)


def verdict_table(root: Path, size: str = "fleet") -> pd.DataFrame:
    """`verdict_rows` from the finished round logs under `root`: `selection` at small (its seeds) and
    `decisive` at `size` (its seeds except the pilot's)."""
    decisive, selection = STUDIES["decisive"], STUDIES["selection"]
    seeds = [s for s in decisive.seeds.get(size, ()) if s not in PILOT_SEEDS]
    fleet = final_results(decisive, size, seeds, root) if seeds else pd.DataFrame()
    return verdict_rows(decisive.registered, final_results(selection, "small", None, root), fleet, size)


def markdown(table: pd.DataFrame, command: str) -> str:
    """The table as a markdown block with a line naming the command that rebuilt it."""
    return "\n".join([markdown_table(table), "", f"Rebuilt by `{command}` from the committed round logs."])


def replace_block(text: str, block: str, where: str) -> str:
    """`text` with what lies between BEGIN and END replaced by `block`; ValueError naming `where` without them."""
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"{where}: no '{BEGIN}' … '{END}' block to rebuild")
    return text[:start + len(BEGIN)] + "\n" + block + "\n" + text[end:]


def write_verdicts(root: Path, doc: Path, size: str = "fleet") -> None:
    """Rebuild the verdict block of `doc` (atomically)."""
    block = markdown(verdict_table(root, size), "fltp experiment verdicts --write docs/results.md")
    atomic_write_text(doc, replace_block(doc.read_text(), block, str(doc)))

