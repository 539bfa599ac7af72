"""Complexity-aware client partitions, training mixtures and the mixed validation set (SPEC §6).

All functions read a metadata table from `complexity.score_corpus` (columns seq_id, city, split, rank,
stratum, ...). Every random choice comes from `np.random.SeedSequence([seed, <purpose tag>, ...])`, so a
seed fixes the result whatever the order of the table's rows.

Within a city the label-Dirichlet over ρ is flwr-datasets' `DirichletPartitioner` (self_balancing=False,
shuffle=False): for each rank it draws client shares ~ Dir(α) from `np.random.default_rng(seed)` and cuts
that rank's rows at the floored cumulative shares, redrawing (10 times) when a client gets fewer than
`min_partition_size` rows. It is deterministic for a seed, covers every row and takes well under a second
for 100k rows. Its 10 redraws are too few for small cities at α = 0.1, so up to `MAX_ATTEMPTS` partitioners
are run with derived seeds before giving up with a `PartitionError`. Rows are shuffled (seeded) before the
cut so that which scenes of a rank a client gets does not depend on seq_id order.
"""

from __future__ import annotations

import warnings
import zlib

import numpy as np
import pandas as pd

from fltp_flower.data.complexity import TRAIN_SPLIT

STRATA = ("E", "M", "H")
MAX_ATTEMPTS = 20
VAL_SPLIT = "val"
_TAG_PARTITION, _TAG_MIXTURE, _TAG_VALIDATION = 1, 2, 3


class PartitionError(ValueError):
    """The requested partition, mixture or validation set cannot be built from this table."""


def derive_seed(*keys: int) -> int:
    """A 32-bit seed derived from integer keys (seed first)."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0])


def _city_key(city: str) -> int:
    return zlib.crc32(city.encode("utf-8"))


def _train_rows(meta: pd.DataFrame) -> pd.DataFrame:
    return meta[meta["split"] == TRAIN_SPLIT] if "split" in meta.columns else meta


def labels_by_id(meta: pd.DataFrame, column: str = "stratum") -> pd.Series:
    """seq_id -> `column`. Where an id has rows in both splits (Argoverse numbers each split from 1), its
    train row: clients hold train scenes."""
    if "split" in meta.columns:
        meta = meta.sort_values("split", key=lambda s: s != TRAIN_SPLIT, kind="stable")
    return meta.drop_duplicates("seq_id").set_index("seq_id")[column]


def clients_per_city(counts: dict[str, int], num_clients: int) -> dict[str, int]:
    """Clients per city ∝ its scene count (largest remainder), at least one per city with scenes.

    Ties are broken by city name. PartitionError when there are fewer clients than cities.
    """
    cities = sorted(c for c, n in counts.items() if n > 0)
    if num_clients < len(cities):
        raise PartitionError(f"{num_clients} clients cannot cover {len(cities)} cities {cities}")
    total = sum(counts[c] for c in cities)
    quota = {c: num_clients * counts[c] / total for c in cities}
    alloc = {c: max(1, int(np.floor(quota[c]))) for c in cities}
    while sum(alloc.values()) < num_clients:
        alloc[max(cities, key=lambda c: (quota[c] - alloc[c], -cities.index(c)))] += 1
    while sum(alloc.values()) > num_clients:
        donors = [c for c in cities if alloc[c] > 1]
        alloc[min(donors, key=lambda c: (quota[c] - alloc[c], cities.index(c)))] -= 1
    return alloc


def _dirichlet_city(
    seq_ids: np.ndarray, rank: np.ndarray, k: int, alpha: float, min_size: int, seed: int, city: str
) -> list[list[str]]:
    """k lists of seq ids: label-Dirichlet(α) over `rank` with every list >= min_size (bounded retries)."""
    import datasets
    from flwr_datasets.partitioner import DirichletPartitioner

    columns = {"rank": rank.astype(np.int64), "row": np.arange(len(rank))}
    dataset = datasets.Dataset.from_dict(columns).with_format("arrow")  # arrow: fast column reads
    for attempt in range(MAX_ATTEMPTS):
        partitioner = DirichletPartitioner(
            num_partitions=k,
            partition_by="rank",
            alpha=float(alpha),
            min_partition_size=min_size,
            self_balancing=False,
            shuffle=False,
            seed=derive_seed(seed, _TAG_PARTITION, _city_key(city), attempt),
        )
        partitioner.dataset = dataset
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                partitioner.load_partition(0)  # triggers the assignment of all partitions
        except ValueError:
            continue
        return [
            seq_ids[np.asarray(partitioner.load_partition(pid)["row"], np.int64)].tolist() for pid in range(k)
        ]
    raise PartitionError(
        f"city {city}: no Dirichlet(α={alpha}) split of {len(seq_ids)} scenes into {k} clients gave every client "
        f">= {min_size} scenes in {MAX_ATTEMPTS * 11} draws; use fewer clients, a smaller min_size or a larger α"
    )


def partition_clients(
    meta: pd.DataFrame, num_clients: int, alpha: float | None, seed: int, min_size: int = 2
) -> dict[int, list[str]]:
    """Client id (0..C−1, cities in name order) -> sorted seq ids of its training scenes.

    Each client holds one city's scenes; within a city a label-Dirichlet(α) over the rank ρ, or a uniform
    random (IID) split when `alpha` is None (sizes differ by at most one).
    """
    if num_clients < 1 or min_size < 0 or (alpha is not None and not alpha > 0):
        raise PartitionError(
            f"need num_clients >= 1, min_size >= 0, α > 0 (got {num_clients}, {min_size}, {alpha})"
        )
    train = _train_rows(meta)
    if train["seq_id"].duplicated().any():
        raise PartitionError("the metadata table repeats seq ids")
    alloc = clients_per_city(train.groupby("city").size().to_dict(), num_clients)
    parts: dict[int, list[str]] = {}
    for city in sorted(alloc):
        rows = train[train["city"] == city].sort_values("seq_id")
        k = alloc[city]
        if len(rows) < k * max(min_size, 1):
            raise PartitionError(
                f"city {city}: {len(rows)} scenes cannot give {k} clients >= {min_size} each"
            )
        order = np.random.default_rng(derive_seed(seed, _TAG_PARTITION, _city_key(city))).permutation(
            len(rows)
        )
        seq_ids = rows["seq_id"].to_numpy(dtype=object)[order]
        if alpha is None:
            lists = [chunk.tolist() for chunk in np.array_split(seq_ids, k)]
        else:
            lists = _dirichlet_city(seq_ids, rows["rank"].to_numpy()[order], k, alpha, min_size, seed, city)
        for chunk in lists:
            parts[len(parts)] = sorted(chunk)
    return parts


def client_cities(meta: pd.DataFrame, parts: dict[int, list[str]]) -> dict[int, str]:
    """Client id -> city, for `parts = partition_clients(meta, ...)` (also names clients left empty)."""
    alloc = clients_per_city(_train_rows(meta).groupby("city").size().to_dict(), len(parts))
    cities = [city for city in sorted(alloc) for _ in range(alloc[city])]
    return {cid: cities[cid] for cid in sorted(parts)}


def _apportion(total: int, weights: np.ndarray, caps: np.ndarray) -> np.ndarray:
    """Integers summing to `total`, each within 1 of total·weight and <= cap (largest remainder)."""
    exact = total * weights
    counts = np.minimum(np.floor(exact + 1e-9).astype(np.int64), caps)
    order = np.argsort(-(exact - counts), kind="stable")
    for i in order:
        if counts.sum() >= total:
            break
        if counts[i] < caps[i] and exact[i] > counts[i] + 1e-9:
            counts[i] += 1
    if counts.sum() != total:
        raise PartitionError(
            f"cannot draw {total} scenes in proportions {weights.tolist()} from {caps.tolist()}"
        )
    return counts


def apply_mixture(
    meta_train: pd.DataFrame, p_h: float, p_m: float, p_e: float, seed: int, size: int | None = None
) -> pd.DataFrame:
    """The rows of a Mix(p_H, p_M, p_E) training corpus drawn without replacement from the strata.

    Total = `size`, or the largest size the strata can supply in these proportions; each stratum's count is
    within one scene of total·p. Rows keep their table order.
    """
    props = np.array([p_e, p_m, p_h], np.float64)  # order of STRATA
    if (props < 0).any() or abs(props.sum() - 1.0) > 1e-6:
        raise ValueError(f"mixture proportions (p_H, p_M, p_E) = {(p_h, p_m, p_e)} must be >= 0 and sum to 1")
    available = np.array([(meta_train["stratum"] == s).sum() for s in STRATA], np.int64)
    used = props > 0
    largest = int(np.floor((available[used] / props[used]).min() + 1e-9))
    if size is None:
        size = largest
    if size > largest or size < 1:
        raise PartitionError(
            f"mixture of {size} scenes infeasible: at most {largest} from strata {available.tolist()}"
        )
    counts = _apportion(size, props, available)
    rng = np.random.default_rng(derive_seed(seed, _TAG_MIXTURE))
    chosen: list[np.ndarray] = []
    for stratum, count in zip(STRATA, counts):
        candidates = np.sort(
            meta_train.loc[meta_train["stratum"] == stratum, "seq_id"].to_numpy(dtype=object)
        )
        chosen.append(rng.choice(candidates, size=int(count), replace=False) if count else candidates[:0])
    picked = set(np.concatenate(chosen).tolist())
    return meta_train[meta_train["seq_id"].isin(picked)]


def validation_set(meta: pd.DataFrame, size: int, seed: int) -> pd.DataFrame:
    """The fixed mixed validation set: `size` rows of the 'val' split, equal thirds E/M/H where possible.

    A stratum with too few scenes gives all it has and the shortfall goes to the others (E, M, H order
    for the remainder). Rows are ordered by stratum (E, M, H) then seq_id. Disjoint from training because
    it only draws 'val' rows.
    """
    val = meta[meta["split"] == VAL_SPLIT]
    if size < 1 or size > len(val):
        raise PartitionError(f"validation size {size} must be in 1..{len(val)} (the 'val' split)")
    available = np.array([(val["stratum"] == s).sum() for s in STRATA], np.int64)
    counts = np.zeros(3, np.int64)
    while counts.sum() < size:  # water-filling: spread what is left over the strata not yet exhausted
        open_ = np.flatnonzero(counts < available)
        left = size - counts.sum()
        share = np.full(open_.size, left // open_.size)
        share[: left % open_.size] += 1
        counts[open_] = np.minimum(counts[open_] + share, available[open_])
    rng = np.random.default_rng(derive_seed(seed, _TAG_VALIDATION))
    blocks = []
    for stratum, count in zip(STRATA, counts):
        rows = val[val["stratum"] == stratum].sort_values("seq_id")
        blocks.append(rows.iloc[np.sort(rng.choice(len(rows), size=int(count), replace=False))])
    return pd.concat(blocks)


def stratum_entropy(meta: pd.DataFrame, parts: dict[int, list[str]], column: str = "stratum") -> float:
    """Mean over clients of the Shannon entropy (nats) of the client's histogram of `column` (skew measure).

    Lower = more skewed; IID clients approach the entropy of the corpus histogram.
    """
    label_of = labels_by_id(meta, column)
    entropies = []
    for ids in parts.values():
        if not ids:
            continue
        freq = label_of.loc[ids].value_counts(normalize=True).to_numpy(np.float64)
        entropies.append(float(-(freq * np.log(freq)).sum()))
    return float(np.mean(entropies)) if entropies else 0.0
