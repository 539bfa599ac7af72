"""Pure client-selection policies (SPEC §4): FLTP family, baselines, Power-of-Choice and Oort.

Every policy follows the `Selector` protocol (see base.py): `query` -> the server asks the named clients
for values -> `select` -> `Selection` (ids, the rule that chose each, the pool and values used) ->
`observe` after training. No Flower imports here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fltp_flower.strategies.selectors.base import (
    AU,
    KAPPA,
    LOSS,
    LOSS_SQ,
    NLL,
    NUM_EXAMPLES,
    BaseSelector,
    Query,
    Selection,
    Selector,
    Values,
    num_candidates,
    num_selected,
)
from fltp_flower.strategies.selectors.dr import DRDeterministic, DRProbabilistic, HighLoss, HighRankRandom
from fltp_flower.strategies.selectors.oort import OortUtility
from fltp_flower.strategies.selectors.power_of_choice import PowerOfChoice
from fltp_flower.strategies.selectors.stale import StaleValueCache
from fltp_flower.strategies.selectors.uncertainty import FLTP_AU, FLTP_NLL, Random

SELECTORS: dict[str, Callable[..., BaseSelector]] = {
    "fltp": Random,
    "random": Random,
    "fltp-nll": FLTP_NLL,
    "fltp-au": FLTP_AU,
    "fltp-dr": DRDeterministic,
    "fltp-dr-prob": DRProbabilistic,
    "high-loss": HighLoss,
    "high-rank-random": HighRankRandom,
    "power-of-choice": PowerOfChoice,
    "oort": OortUtility,
}


def make_selector(
    name: str,
    *,
    num_clients: int | None = None,
    f1: float | None = None,
    f2: float | None = None,
    **params: Any,
) -> BaseSelector:
    """Build the policy registered as `name` with its constructor's keyword `params` (k1, k2, nu, d,
    max_staleness, Oort's settings). k1 may instead be given as f1 with num_clients (k1 = max(1, ⌊f1·C⌋)),
    and k2 as f2 (k2 = max(k1, ⌊f2·C⌋), f2 >= f1)."""
    if name not in SELECTORS:
        raise ValueError(f"unknown selector {name!r}; known: {', '.join(sorted(SELECTORS))}")
    if f1 is not None or f2 is not None:
        if num_clients is None or f1 is None:
            raise ValueError("f1/f2 need num_clients and f1")
        params.setdefault("k1", num_selected(f1, num_clients))
        if f2 is not None:
            params.setdefault("k2", num_candidates(f1, f2, num_clients))
    try:
        return SELECTORS[name](**params)
    except TypeError as err:
        raise ValueError(f"selector {name!r}: bad parameters {sorted(params)}: {err}") from err


__all__ = [
    "AU",
    "FLTP_AU",
    "FLTP_NLL",
    "KAPPA",
    "LOSS",
    "LOSS_SQ",
    "NLL",
    "NUM_EXAMPLES",
    "SELECTORS",
    "BaseSelector",
    "DRDeterministic",
    "DRProbabilistic",
    "HighLoss",
    "HighRankRandom",
    "OortUtility",
    "PowerOfChoice",
    "Query",
    "Random",
    "Selection",
    "Selector",
    "StaleValueCache",
    "Values",
    "make_selector",
    "num_candidates",
    "num_selected",
]
