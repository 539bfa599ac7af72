"""Client partitions, mixtures and the validation set (SPEC §6) on seeded synthetic metadata tables."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from fltp_flower.data.complexity import strata
from fltp_flower.data.partition import (
    PartitionError,
    apply_mixture,
    client_cities,
    clients_per_city,
    partition_clients,
    stratum_entropy,
    validation_set,
)


def synthetic_meta(n: int, seed: int, val_fraction: float = 0.0) -> pd.DataFrame:
    """n rows, two cities (45/55 %), uniform ranks 0..9, a `val_fraction` of them in the 'val' split."""
    rng = np.random.default_rng(seed)
    rank = rng.integers(0, 10, n)
    return pd.DataFrame(
        {
            "seq_id": [f"s{i:05d}" for i in range(n)],
            "city": rng.choice(["PIT", "MIA"], n, p=[0.45, 0.55]),
            "split": np.where(rng.random(n) < val_fraction, "val", "train"),
            "rank": rank,
            "stratum": strata(rank),
        }
    )


def strata_meta(counts: dict[str, int], split: str = "train") -> pd.DataFrame:
    labels = [s for s, k in counts.items() for _ in range(k)]
    rank = np.array([{"E": 0, "M": 4, "H": 8}[s] for s in labels])
    return pd.DataFrame(
        {
            "seq_id": [f"{split}{i:04d}" for i in range(len(labels))],
            "city": "PIT",
            "split": split,
            "rank": rank,
            "stratum": labels,
        }
    )


META = synthetic_meta(3000, seed=0, val_fraction=0.1)
TRAIN = META[META["split"] == "train"]


def test_clients_per_city_largest_remainder() -> None:
    # paper split: quotas 46.38 / 53.62 -> floors 46 + 53, the leftover client goes to MIA (.62 > .38)
    assert clients_per_city({"PIT": 95521, "MIA": 110421}, 100) == {"MIA": 54, "PIT": 46}
    assert clients_per_city({"A": 1, "B": 999}, 10) == {"A": 1, "B": 9}  # every city gets one
    assert clients_per_city({"A": 0, "B": 5}, 3) == {"B": 3}
    assert clients_per_city({"A": 2, "B": 1, "C": 1}, 3) == {"A": 1, "B": 1, "C": 1}
    with pytest.raises(PartitionError):
        clients_per_city({"A": 1, "B": 1, "C": 1}, 2)


@pytest.mark.parametrize("alpha", [0.1, 0.5, 1.0, None])
def test_partition_is_disjoint_covering_city_pure_and_large_enough(alpha: float | None) -> None:
    parts = partition_clients(META, num_clients=12, alpha=alpha, seed=4, min_size=5)
    assert sorted(parts) == list(range(12))
    ids = [s for v in parts.values() for s in v]
    assert len(ids) == len(set(ids))
    assert set(ids) == set(TRAIN["seq_id"])  # covers the train split, never 'val'
    city_of = META.set_index("seq_id")["city"]
    assert all(city_of.loc[v].nunique() == 1 for v in parts.values())
    assert min(len(v) for v in parts.values()) >= 5
    cities = client_cities(META, parts)
    assert all(city_of.loc[v].iloc[0] == cities[c] for c, v in parts.items())
    counts = TRAIN.groupby("city").size()  # 1433 MIA / 1253 PIT: 12 * 0.534 = 6.4 -> 6 MIA clients
    assert sum(c == "MIA" for c in cities.values()) == 6 == round(12 * counts["MIA"] / counts.sum())


def test_partition_is_deterministic_per_seed_and_independent_of_row_order() -> None:
    first = partition_clients(META, 10, 0.5, seed=1)
    shuffled = META.sample(frac=1.0, random_state=7)
    assert partition_clients(shuffled, 10, 0.5, seed=1) == first
    assert partition_clients(META, 10, 0.5, seed=2) != first
    assert partition_clients(META, 10, None, seed=1) == partition_clients(shuffled, 10, None, seed=1)
    assert partition_clients(META, 10, None, seed=1) != partition_clients(META, 10, None, seed=2)


def test_iid_sizes_differ_by_at_most_one_within_a_city() -> None:
    parts = partition_clients(META, 9, None, seed=0)
    cities = client_cities(META, parts)
    for city in set(cities.values()):
        sizes = [len(parts[c]) for c in parts if cities[c] == city]
        assert max(sizes) - min(sizes) <= 1


def test_skew_falls_as_alpha_grows() -> None:
    meta = synthetic_meta(4000, seed=11)
    alphas = [0.1, 0.5, 1.0, None]
    by_stratum = [
        np.mean([stratum_entropy(meta, partition_clients(meta, 20, a, s)) for s in range(3)]) for a in alphas
    ]
    by_rank = [stratum_entropy(meta, partition_clients(meta, 20, a, 0), column="rank") for a in alphas]
    assert by_stratum == sorted(by_stratum) and len(set(by_stratum)) == 4, by_stratum
    assert by_rank == sorted(by_rank) and len(set(by_rank)) == 4, by_rank
    assert by_stratum[-1] == pytest.approx(np.log(3), abs=0.03)  # IID: near the corpus's E/M/H entropy


def test_infeasible_partitions_raise_a_clear_error() -> None:
    small = synthetic_meta(200, seed=3)
    with pytest.raises(PartitionError, match="cannot give"):
        partition_clients(small, 20, 0.5, seed=0, min_size=20)
    with pytest.raises(PartitionError, match="Dirichlet"):
        partition_clients(small, 20, 0.01, seed=0, min_size=8)
    with pytest.raises(PartitionError):
        partition_clients(small, 4, 0.0, seed=0)


def test_stratum_entropy_hand_example() -> None:
    meta = pd.DataFrame({"seq_id": list("abcd"), "stratum": list("EEEH"), "rank": [0, 1, 2, 9]})
    assert stratum_entropy(meta, {0: ["a", "b"], 1: ["c", "d"]}) == pytest.approx(np.log(2) / 2)
    assert stratum_entropy(meta, {0: ["a", "b"], 1: ["c", "d"]}, column="rank") == pytest.approx(np.log(2))


@pytest.mark.parametrize(
    "mix", [(0.25, 0.0, 0.75), (0.5, 0.5, 0.0), (0.75, 0.25, 0.0), (1 / 3, 1 / 3, 1 / 3)]
)
def test_mixture_proportions_within_one_scene(mix: tuple[float, float, float]) -> None:
    meta = strata_meta({"E": 300, "M": 400, "H": 300})
    drawn = apply_mixture(meta, *mix, seed=5)
    available = {"E": 300, "M": 400, "H": 300}
    largest = min(available[s] / p for s, p in zip("HME", mix) if p > 0)
    assert len(drawn) == int(np.floor(largest + 1e-9))
    counts = drawn["stratum"].value_counts()
    for stratum, p in zip("HME", mix):
        assert abs(counts.get(stratum, 0) - p * len(drawn)) < 1
    assert drawn["seq_id"].is_unique and set(drawn["seq_id"]) <= set(meta["seq_id"])


def test_mixture_hand_sizes_and_errors() -> None:
    meta = strata_meta({"E": 300, "M": 400, "H": 300})
    counts = apply_mixture(meta, 0.5, 0.5, 0.0, seed=0)["stratum"].value_counts().to_dict()
    assert counts == {"H": 300, "M": 300}  # min(300 / .5, 400 / .5) = 600
    counts = apply_mixture(meta, 0.25, 0.0, 0.75, seed=0)["stratum"].value_counts().to_dict()
    assert counts == {"E": 300, "H": 100}  # min(300 / .25, 300 / .75) = 400
    sized = apply_mixture(meta, 0.25, 0.0, 0.75, seed=0, size=101)
    assert len(sized) == 101 and abs((sized["stratum"] == "H").sum() - 25.25) < 1
    assert apply_mixture(meta, 0.5, 0.5, 0.0, seed=0).equals(apply_mixture(meta, 0.5, 0.5, 0.0, seed=0))
    assert not apply_mixture(meta, 0.5, 0.25, 0.25, seed=0).equals(
        apply_mixture(meta, 0.5, 0.25, 0.25, seed=1)
    )
    with pytest.raises(ValueError, match="sum to 1"):
        apply_mixture(meta, 0.5, 0.4, 0.0, seed=0)
    with pytest.raises(PartitionError):
        apply_mixture(meta, 0.5, 0.5, 0.0, seed=0, size=601)


def test_validation_set_equal_thirds_with_water_filling() -> None:
    meta = pd.concat([strata_meta({"E": 500}, "train"), strata_meta({"E": 50, "M": 40, "H": 10}, "val")])
    for size, expected in (
        (30, {"E": 10, "M": 10, "H": 10}),
        (60, {"E": 25, "M": 25, "H": 10}),
        (31, {"E": 11, "M": 10, "H": 10}),
    ):
        val = validation_set(meta, size, seed=3)
        assert val["stratum"].value_counts().to_dict() == expected
        assert (val["split"] == "val").all() and val["seq_id"].is_unique
    assert validation_set(meta, 30, seed=3).equals(validation_set(meta, 30, seed=3))
    assert not validation_set(meta, 30, seed=3).equals(validation_set(meta, 30, seed=4))
    with pytest.raises(PartitionError):
        validation_set(meta, 101, seed=0)


def test_validation_set_is_disjoint_from_training_clients() -> None:
    val = validation_set(META, 60, seed=0)
    parts = partition_clients(META, 8, 0.5, seed=0)
    assert not set(val["seq_id"]) & {s for v in parts.values() for s in v}
