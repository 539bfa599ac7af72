"""Per-seed report tables: one row per cell, each measure's values over the seeds joined "a / b"."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import pandas as pd


def per_seed_table(runs: Sequence[tuple[str, int, pd.DataFrame]], order: Sequence[str],
                   measure: Callable[[pd.DataFrame], dict[str, float]], decimals: Mapping[str, int]) -> pd.DataFrame:
    """Per cell in `order` (cells without runs left out), `measure` of each seed's table in seed order, joined
    "a / b" with `decimals` per key (0 where not given); "n/a" where a value is NaN. `runs`: (cell, seed, table)."""
    out = []
    for cell in order:
        done = sorted(((seed, measure(t)) for c, seed, t in runs if c == cell), key=lambda r: r[0])
        if done:
            out.append({"cell": cell, "seeds": " / ".join(str(seed) for seed, _ in done),
                        **{k: " / ".join("n/a" if math.isnan(v[k]) else f"{v[k]:.{decimals.get(k, 0)}f}"
                                         for _, v in done) for k in done[0][1]}})
    return pd.DataFrame(out)
