"""The FLTP strategies for Flower's ServerApp (docs/strategies.md)::

    from fltp_flower.strategies import FLTPDR
    strategy = FLTPDR(fraction_train=0.1, nu=15, seed=0)

`selectors` (the pure selection maths) imports no Flower; the strategy classes are loaded on first access.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["FLTP", "FLTPAU", "FLTPDR", "FLTPNLL", "STRATEGIES", "FLTPDRProb", "FLTPStrategy", "HighLoss",
           "HighRankRandom", "Oort", "PowerOfChoice", "Random", "SelectionStrategy", "TooFewClientsError",
           "strategy_class"]
_FLTP = ("FLTPStrategy", "TooFewClientsError")


def __getattr__(name: str) -> Any:
    if name in _FLTP:
        return getattr(importlib.import_module("fltp_flower.strategies.fltp"), name)
    if name in __all__:
        return getattr(importlib.import_module("fltp_flower.strategies.named"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
