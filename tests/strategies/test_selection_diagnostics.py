"""Selection diagnostics of study reports: distinct clients, the top client's share, per-round Jaccard overlap."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from fltp_flower.experiments.diagnostics import mean_jaccard, overlap_table, spread, spread_table


def _sel(rounds: dict[int, list[int]]) -> pd.DataFrame:
    return pd.DataFrame([{"round": r, "id": c, "rule": "x"} for r, ids in rounds.items() for c in ids])


def test_spread_counts_distinct_clients_and_the_most_trained_share() -> None:
    s = spread(_sel({1: [0, 1], 2: [0, 2], 3: [0, 3], 4: [4, 1]}))
    assert s == {"rounds": 4.0, "distinct clients": 5.0, "top client's share": 0.75}  # client 0 in 3 of 4


def test_spread_ignores_round_zero_and_an_empty_log() -> None:
    assert spread(_sel({0: [9], 1: [1]}))["distinct clients"] == 1.0
    assert math.isnan(spread(pd.DataFrame(columns=["round", "id", "rule"]))["distinct clients"])


def test_jaccard_is_per_round_then_averaged_over_common_rounds() -> None:
    a = _sel({1: [0, 1], 2: [0, 1], 3: [5, 6]})
    b = _sel({1: [0, 1], 2: [1, 2]})  # round 3 missing in b: left out
    assert mean_jaccard(a, b) == pytest.approx((1.0 + 1 / 3) / 2)
    assert mean_jaccard(a, a) == 1.0
    assert mean_jaccard(_sel({1: [0]}), _sel({1: [1]})) == 0.0


def test_tables_pair_cells_of_one_group_and_seed_only() -> None:
    same = _sel({1: [0, 1], 2: [0, 1]})
    runs = [("dr/a0.1", 1, same), ("hl/a0.1", 1, same), ("dr/a1", 1, _sel({1: [7, 8]})),
            ("hl/a0.1", 2, same)]
    order = ["dr/a0.1", "hl/a0.1", "dr/a1"]
    overlap = overlap_table(runs, order)
    assert overlap[["cell", "with"]].values.tolist() == [["dr/a0.1", "hl/a0.1"]]  # not across groups
    assert overlap.iloc[0]["seeds"] == "1" and overlap.iloc[0]["mean"] == "1.00"  # seed 2 has one cell only
    spread_rows = spread_table(runs, order)
    assert spread_rows.set_index("cell").loc["hl/a0.1", "seeds"] == "1 / 2"
    assert spread_rows.set_index("cell").loc["dr/a1", "distinct clients trained"] == "2"
