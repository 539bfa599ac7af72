"""Selection diagnostics of a study's runs: do the rules train different vehicles?

Per run (cell × seed), from the round log's `/fl/round/selection` (rounds ≥ 1): the number of distinct clients
trained, and the largest share of rounds one client trained in. Per pair of cells of the same group and seed: the
mean over their common rounds of the Jaccard index |A ∩ B| / |A ∪ B| of the two selected sets. Two rules that
train the same vehicles cannot give different models, so these say whether a comparison can differ at all.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import combinations

import numpy as np
import pandas as pd

from fltp_flower.experiments.studies import group_of
from fltp_flower.experiments.tables import per_seed_table

Run = tuple[str, int, pd.DataFrame]  # (cell, seed, `RunData.selection`: round, id, rule)


def selected_sets(selection: pd.DataFrame) -> dict[int, frozenset[int]]:
    """round -> the clients selected in it (rounds ≥ 1)."""
    if selection.empty:
        return {}
    rows = selection[selection["round"] >= 1]
    return {int(r): frozenset(int(i) for i in g["id"]) for r, g in rows.groupby("round")}


def spread(selection: pd.DataFrame) -> dict[str, float]:
    """distinct clients trained, rounds, and the largest share of rounds one client trained in (NaN if none)."""
    sets = selected_sets(selection)
    if not sets:
        return {"rounds": float("nan"), "distinct clients": float("nan"), "top client's share": float("nan")}
    counts = pd.Series([c for s in sets.values() for c in s]).value_counts()
    return {"rounds": float(len(sets)), "distinct clients": float(len(counts)),
            "top client's share": float(counts.iloc[0]) / len(sets)}


def mean_jaccard(a: pd.DataFrame, b: pd.DataFrame) -> float:
    """Mean per-round Jaccard index of two runs' selected sets over the rounds both have (NaN if none)."""
    sa, sb = selected_sets(a), selected_sets(b)
    common = sorted(set(sa) & set(sb))
    if not common:
        return float("nan")
    return float(np.mean([len(sa[r] & sb[r]) / len(sa[r] | sb[r]) if sa[r] | sb[r] else 1.0 for r in common]))


def _spread_columns(selection: pd.DataFrame) -> dict[str, float]:
    s = spread(selection)
    return {"distinct clients trained": s["distinct clients"], "top client's share of rounds": s["top client's share"]}


def spread_table(runs: Sequence[Run], order: Sequence[str]) -> pd.DataFrame:
    """Per cell in `order`: seeds, distinct clients trained and the top client's share of rounds, per seed."""
    return per_seed_table(runs, order, _spread_columns, {"top client's share of rounds": 2})


def overlap_table(runs: Sequence[Run], order: Sequence[str]) -> pd.DataFrame:
    """Per pair of cells of the same group (in `order`), the mean per-round Jaccard of each seed both ran, and
    its mean over those seeds."""
    by = {(c, seed): sel for c, seed, sel in runs}
    out = []
    for a, b in combinations([c for c in order if any(c == r[0] for r in runs)], 2):
        if group_of(a) != group_of(b):
            continue
        seeds = sorted({s for c, s in by if c == a} & {s for c, s in by if c == b})
        values = [mean_jaccard(by[(a, s)], by[(b, s)]) for s in seeds]
        if values:
            finite = [v for v in values if not math.isnan(v)]
            out.append({"cell": a, "with": b, "seeds": " / ".join(map(str, seeds)),
                        "mean Jaccard per seed": " / ".join("n/a" if math.isnan(v) else f"{v:.2f}" for v in values),
                        "mean": f"{np.mean(finite):.2f}" if finite else "n/a"})
    return pd.DataFrame(out)
