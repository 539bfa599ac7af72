"""The paper's studies (SPEC §8) as grids of run configs, at two sizes.

A study is a list of cells; a cell is a plain `flwr run .` run config (plus the federation's number of
SuperNodes), run once per seed. `small` is made for a 2-core CPU machine, `paper` has the paper's settings
(C = 100, E = 4, B = 32, R = 250). Every cell of a study shares the seed's partition and initial model, so
methods compare paired, seed by seed. Seeds: 1, 2, 3 at `paper`; at `small` the headline study `selection` has
1, 2, 3 and the others 1, 2 (the compute of this 2-core machine; `--seeds` runs more).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

SIZES = ("small", "paper")  # every study has these; `fleet` belongs to `decisive` alone (below)

# The shared part of every cell, per size (run-config keys as in pyproject's [tool.flwr.app.config]).
BASE: dict[str, dict[str, Any]] = {
    # chosen on pilots with seeds 7 and 0 (docs/logs/pilot-small-seed7/, pilot-small-seed0/), which the studies
    # do not report: their seeds are 1, 2, 3
    "small": {"data": "synthetic:medium", "model": "hivt-64", "num-server-rounds": 16, "f1": 0.3, "f2": 1.0,
              "local-epochs": 5, "batch-size": 32, "lr": 0.003, "alpha": 0.5, "val-size": 60,
              "eval-interval": 4, "record-scenes": 0},
    "paper": {"data": "synthetic:large", "model": "hivt-64", "num-server-rounds": 250, "f1": 0.1, "f2": 1.0,
              "local-epochs": 4, "batch-size": 32, "lr": 0.0005, "alpha": 0.5, "val-size": 600,
              "eval-interval": 10, "record-scenes": 6},
}
# `fleet`: a federation where the selection rules have room to differ (issue 26): C = 50, f1 = 0.1 (k1 = 5) as in
# the paper, alpha = 0.1, >= 500 validation scenes, from a random model. PROVISIONAL until the pilot (seeds 101 and
# 102, which no reported table uses) has run: docs/preregistration.md then fixes these settings before any run
# that is reported. The pilot runs R = 24: the learning rate is constant and no rule depends on R, so its
# evaluations at rounds 16 and 20 are those of runs with R = 16 and 20, and §4 picks R from them. The round
# timeout is 1800 s (not 600): at C = 50 on 2 cores, first contact and the largest client (1,765 scenes) took
# longer than 600 s in the partial pilot, and a timed-out client is a lost update.
BASE["fleet"] = {"data": "synthetic:large", "model": "hivt-64", "num-server-rounds": 24, "f1": 0.1, "f2": 1.0,
                 "local-epochs": 1, "batch-size": 32, "lr": 0.003, "alpha": 0.1, "val-size": 600,
                 "eval-interval": 4, "record-scenes": 0, "loss-sample": 32, "round-timeout": 1800.0}
CLIENTS = {"small": 10, "paper": 100, "fleet": 50}
PILOT_SEEDS = (101, 102)  # the `fleet` pilot's seeds: chosen before any run, reported in no table
SMOKE = {"data": "synthetic:tiny", "model": "hivt-64", "num-server-rounds": 2, "f1": 0.5, "local-epochs": 1,
         "batch-size": 16, "lr": 0.003, "alpha": 0.5, "val-size": 12, "eval-interval": 1, "record-scenes": 0}


def group_of(cell: str) -> str:
    """The group of cell "<method>/<group>" ("" for a cell without one)."""
    return cell.split("/", 1)[1] if "/" in cell else ""


@dataclass(frozen=True)
class Cell:
    """One configuration of a study: `config` overrides the size's base run config; `clients` = C.

    A cell with `config["kind"] == "central"` is not a federated run but `fltp train-central` on the
    federated runs' manifest (same partition, same validation set): on every client's data, or with
    `config["client"]` on that client's partition only ("w/o FL"), for `config["epochs"]` epochs."""

    name: str
    config: dict[str, Any]
    clients: int

    @property
    def central(self) -> bool:
        return self.config.get("kind") == "central"

    @property
    def length(self) -> int:
        """Rounds (federated) or epochs (central) a finished log holds."""
        return int(self.config["epochs"] if self.central else self.config["num-server-rounds"])

    def run_config(self, seed: int) -> dict[str, Any]:
        return {**self.config, "seed": seed}

    def key(self, seed: int) -> str:
        """8 hex digits of the sha1 of the cell's full run config and C: a finished log is reused only for
        exactly this config."""
        text = json.dumps({"config": self.run_config(seed), "clients": self.clients}, sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:8]


@dataclass(frozen=True)
class Study:
    """`grid(size)` -> (cell name, overrides) pairs. Paired differences are taken to the `reference` cell
    of the same group: for cell "<method>/<group>" the cell "<reference>/<group>" when there is one, else
    "<reference>". `contender`: the method a claim says is best (e.g. "fltp-dr"); the report also pairs it
    with every other method of its group. `pairs`: further (cell, against) paired differences a claim rests on."""

    name: str
    description: str
    grid: Callable[[str], list[tuple[str, dict[str, Any]]]]
    reference: str
    sizes: tuple[str, ...] = SIZES
    seeds: dict[str, tuple[int, ...]] = field(default_factory=lambda: {"small": (1, 2), "paper": (1, 2, 3)})
    contender: str = ""
    by_stratum: bool = False  # the report also tabulates each cell's final metrics per validation stratum E / M / H
    by_round: bool = False  # the report also compares the cells at every evaluated round (claims on convergence)
    pairs: tuple[tuple[str, str], ...] = ()
    registered: tuple[tuple[str, str], ...] = ()  # the pre-registered family (contender, reference): verdicts

    def reference_of(self, cell: str, names: list[str]) -> str:
        """The cell `cell` is compared with (see the class docstring)."""
        group = group_of(cell)
        candidate = f"{self.reference}/{group}" if group else self.reference
        return candidate if candidate in names else self.reference

    def cells(self, size: str) -> list[Cell]:
        if size == "smoke":
            base, clients = SMOKE, 4
        elif size in BASE:
            base, clients = BASE[size], CLIENTS[size]
        else:
            raise ValueError(f"unknown size {size!r}; choose from {sorted(BASE)}")
        out = []
        for name, overrides in self.grid(size):
            config = {**base, **overrides}
            out.append(Cell(name, config, int(config.pop("clients", clients))))
        return out


def _fl_vs_local(size: str) -> list[tuple[str, dict[str, Any]]]:
    f1 = 0.1 if size == "paper" else 0.3
    epochs = {"paper": (60, 200), "small": (12, 40)}.get(size, (1, 1))
    return [("fltp", {"strategy": "fltp", "f1": f1}),
            ("centralized", {"kind": "central", "epochs": epochs[0]}),
            ("client0-without-fl", {"kind": "central", "client": 0, "epochs": epochs[1]})]


def _selection(size: str) -> list[tuple[str, dict[str, Any]]]:
    alphas = (0.1, 1.0) if size == "small" else (0.1, 0.5, 1.0)
    nu = 1 if size == "small" else 15
    f1 = 0.3
    methods = [("random", {"strategy": "fltp"}), ("high-loss", {"strategy": "high-loss"}),
               ("fltp-nll", {"strategy": "fltp-nll", "f2": 0.6}),
               ("high-rank-random", {"strategy": "high-rank-random", "nu": nu}),
               ("fltp-dr", {"strategy": "fltp-dr", "nu": nu})]
    return [(f"{m}/alpha{a:g}", {**cfg, "alpha": a, "f1": f1}) for a in alphas for m, cfg in methods]


def _uncertainty(size: str) -> list[tuple[str, dict[str, Any]]]:
    out = [("fltp", {"strategy": "fltp", "f1": 0.1 if size == "paper" else 0.2})]
    for f2 in (0.15, 0.30) if size == "paper" else (0.3, 0.6):
        for s in ("fltp-nll", "fltp-au"):
            out.append((f"{s}/f2-{f2:g}", {"strategy": s, "f2": f2, "f1": 0.1 if size == "paper" else 0.2}))
    return out


def _mixture(size: str) -> list[tuple[str, dict[str, Any]]]:
    mixes = [(0.75, 0, 0.25), (0.75, 0.25, 0), (0.5, 0, 0.5), (0.5, 0.5, 0), (0.25, 0, 0.75), (0.25, 0.75, 0)]
    return [(f"mix-{h:g}-{m:g}-{e:g}", {"strategy": "fltp-dr", "nu": 1 if size == "small" else 15,
                                        "mixture": f"{h:g},{m:g},{e:g}"}) for h, m, e in mixes]


# The scenes every mix of `mixture` can draw from synthetic:medium's training strata (360 E / 480 M / 360 H) at
# `small`: Mix(0.75, 0, 0.25), Mix(0.75, 0.25, 0) and Mix(0.25, 0, 0.75) allow 480 at most (`fltp experiment report
# mixture` lists each run's corpus), so that `mixture-fixed`'s mixes differ in make-up only.
FIXED_MIXTURE_SCENES = {"small": 480}


def _mixture_fixed(size: str) -> list[tuple[str, dict[str, Any]]]:
    return [(name, {**cfg, "mixture-size": FIXED_MIXTURE_SCENES[size]}) for name, cfg in _mixture(size)]


def _f1(size: str) -> list[tuple[str, dict[str, Any]]]:
    clients = CLIENTS.get(size, 4)
    return [(f"f1-{f:g}", {"strategy": "fltp-dr", "f1": f, "nu": max(1, int(f * clients) // 2)})
            for f in (0.1, 0.2, 0.3)]


def _nu(size: str) -> list[tuple[str, dict[str, Any]]]:
    values = (0, 10, 15, 30) if size == "paper" else (0, 1, 2, 3)
    return [(f"nu-{n}", {"strategy": "fltp-dr", "f1": 0.3, "nu": n}) for n in values]


def _complexity_grid(size: str) -> list[tuple[str, dict[str, Any]]]:
    # "mixed" is the plain config (no mixture key), so that it is the same run as FLTP in fl-vs-local and beyond
    return [(f"train-{s}", {"strategy": "fltp", **({"mixture": mix} if mix else {})})
            for s, mix in (("E", "0,0,1"), ("M", "0,1,0"), ("H", "1,0,0"), ("mixed", ""))]


def _beyond(size: str) -> list[tuple[str, dict[str, Any]]]:
    nu = 1 if size == "small" else 15
    return [("random", {"strategy": "fltp"}), ("fltp-dr", {"strategy": "fltp-dr", "nu": nu}),
            ("power-of-choice", {"strategy": "power-of-choice", "f2": 0.6}), ("oort", {"strategy": "oort"}),
            ("fltp-dr-prob", {"strategy": "fltp-dr-prob", "nu": nu}),
            ("fltp-dr-prob-hajek", {"strategy": "fltp-dr-prob", "nu": nu, "aggregation": "hajek"}),
            ("fltp-dr-stale2", {"strategy": "fltp-dr", "nu": nu, "max-staleness": 2})]


def _decisive(size: str) -> list[tuple[str, dict[str, Any]]]:
    """The paper's headline comparison at alpha = 0.1 (nu = floor(k1 / 2) = 2 of k1 = 5)."""
    return [("random", {"strategy": "fltp"}), ("high-loss", {"strategy": "high-loss"}),
            ("fltp-dr", {"strategy": "fltp-dr", "nu": 2})]


def _composition(size: str) -> list[tuple[str, dict[str, Any]]]:
    """FLTP-DR (nu = 1 of k1 = 3) over Flower's aggregators, DP and a poisoning vehicle (issue 27). Parameters
    fixed a priori, not tuned: FedProx mu = 0.01 and FedAdam eta = 0.01, tau = 1e-3 (the middle of their papers'
    grids); a trimmed mean that drops 1 of 3 at each end (the median); DP clip norm 1 with noise multipliers
    0.01 and 0.1. The poisoning vehicle returns its update sign-flipped in every round it is selected; it is the
    vehicle FLTP-DR's complexity rule (nu = 1, kappa-bar is static) trains in every round, the top kappa-bar of the
    seed's partition, fixed before any training: client 7 for seed 1, client 5 for seed 2 (the registration of
    `fedavg`'s runs, `/fl/round/selection` rule "top-complexity"). Each is in no top-loss pick of the other seed's
    honest run. (Client 0, the first choice, is never selected at this size, so it would poison nothing.)"""
    dr = {"strategy": "fltp-dr", "nu": 1}
    trimmed = {"aggregator": "fedtrimmedavg", "aggregator-args": "beta=0.34"}
    poison = {"attack": "sign-flip", "attack-clients": "5,7", "attack-scale": 1.0}
    return [("fedavg", dr),
            ("fedprox", {**dr, "aggregator": "fedprox", "aggregator-args": "proximal_mu=0.01"}),
            ("fedadam", {**dr, "aggregator": "fedadam", "aggregator-args": "eta=0.01,tau=0.001"}),
            ("trimmed-mean", {**dr, **trimmed}),
            ("dp-z0.01", {**dr, "dp": "server-fixed", "dp-clip-norm": 1.0, "dp-noise-multiplier": 0.01}),
            ("dp-z0.1", {**dr, "dp": "server-fixed", "dp-clip-norm": 1.0, "dp-noise-multiplier": 0.1}),
            ("poisoned-fedavg", {**dr, **poison}),
            ("poisoned-trimmed-mean", {**dr, **trimmed, **poison})]


def _smoke(size: str) -> list[tuple[str, dict[str, Any]]]:
    return [("random", {"strategy": "fltp"}), ("fltp-dr", {"strategy": "fltp-dr", "nu": 1}),
            ("centralized", {"kind": "central", "epochs": 1})]


# the paper's claim "at a fixed p_H the rest on M is at least as good as on E"
MIXTURE_PAIRS = (("mix-0.25-0.75-0", "mix-0.25-0-0.75"), ("mix-0.5-0.5-0", "mix-0.5-0-0.5"),
                 ("mix-0.75-0.25-0", "mix-0.75-0-0.25"))

STUDIES: dict[str, Study] = {s.name: s for s in (
    Study("fl-vs-local", "FLTP vs one client trained only on its own data vs centralized training on all of "
          "it, on the same validation set (paper Table 'Performance on Argoverse Validation Set')", _fl_vs_local,
          "fltp"),
    Study("selection", "Random, High Loss, FLTP-NLL, High Rank + Random, FLTP-DR at several α (paper Table "
          "'Performance comparison across selection methods')", _selection, "random",
          seeds={"small": (1, 2, 3), "paper": (1, 2, 3)}, contender="fltp-dr"),
    Study("uncertainty", "FLTP vs FLTP-NLL / FLTP-AU at two f2 (paper Table 'Performance on Argoverse "
          "Validation Set')", _uncertainty, "fltp", by_round=True),
    Study("mixture", "training mixture Mix(p_H, p_M, p_E) (paper Table 'Consolidated', Panel A)", _mixture,
          "mix-0.25-0-0.75", pairs=MIXTURE_PAIRS),
    Study("mixture-fixed", "the mixtures of `mixture`, each drawn at the same number of scenes (the most every mix "
          "allows), so that they differ in make-up, not size", _mixture_fixed, "mix-0.25-0-0.75",
          sizes=("small",), pairs=MIXTURE_PAIRS),
    Study("f1", "selection ratio f1 (Panel B)", _f1, "f1-0.1"),
    Study("nu", "balance ν of FLTP-DR (Panel C)", _nu, "nu-0"),
    Study("complexity-grid", "training complexity E / M / H / mixed, validated per stratum (paper Fig. "
          "'complexity analysis')", _complexity_grid, "train-mixed", by_stratum=True),
    Study("beyond", "Power-of-Choice, Oort, FLTP-DR-prob with and without Hájek weighting, FLTP-DR with "
          "reused losses, against Random and FLTP-DR", _beyond, "random", contender="fltp-dr",
          pairs=(("fltp-dr-prob-hajek", "fltp-dr-prob"), ("fltp-dr-stale2", "fltp-dr"))),
    Study("decisive", "Random, High Loss and FLTP-DR at alpha = 0.1 in a federation of 50 vehicles where the "
          "rules train different vehicles (issue 26; settings provisional until the pilot)", _decisive, "random",
          sizes=("fleet",), seeds={"fleet": PILOT_SEEDS}, contender="fltp-dr",
          registered=(("fltp-dr", "random"), ("fltp-dr", "high-loss"), ("high-loss", "random"))),
    Study("composition", "FLTP-DR with Flower's FedAvg, FedProx, FedAdam, a trimmed mean, DP at two noise levels, "
          "and a sign-flipping vehicle under FedAvg and the trimmed mean (issue 27)", _composition, "fedavg",
          sizes=("small",), seeds={"small": (1, 2)},
          pairs=(("poisoned-trimmed-mean", "trimmed-mean"), ("poisoned-trimmed-mean", "poisoned-fedavg"))),
    Study("smoke", "two federated cells of two rounds and a one-epoch centralized cell on synthetic:tiny (the "
          "CI end-to-end test)", _smoke, "random",
          sizes=("smoke",), seeds={"smoke": (0,)}, registered=(("fltp-dr", "random"),)),
)}


def get_study(name: str) -> Study:
    try:
        return STUDIES[name]
    except KeyError:
        raise ValueError(f"unknown study {name!r}; choose from {sorted(STUDIES)}") from None
