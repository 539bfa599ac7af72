"""The partition manifest: build, JSON round trip, and DataError on bad or partial files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fltp_flower.data.complexity import FEATURE_NAMES, NormConstants, complexity, rank_edges, ranks, strata
from fltp_flower.data.errors import DataError
from fltp_flower.data.manifest import DataSource, build_manifest, read_manifest, write_manifest

SOURCE = DataSource(root="/data/synth", kind="synthetic", preset="tiny", seed=7)


def scored_meta(n: int = 1200, seed: int = 0) -> pd.DataFrame:
    """A metadata table scored like `score_corpus` from random raw features (train constants)."""
    rng = np.random.default_rng(seed)
    features = np.stack(
        [rng.integers(0, 3, n), rng.uniform(0, 15, n), rng.uniform(0, 100, n), rng.integers(2, 60, n)], axis=1
    ).astype(float)
    split = np.where(rng.random(n) < 0.2, "val", "train")
    consts = NormConstants.from_features(features[split == "train"])
    kappa = complexity(features, consts)
    rank = ranks(kappa, rank_edges(kappa[split == "train"]))
    meta = pd.DataFrame(
        {"seq_id": [f"q{i}" for i in range(n)], "city": rng.choice(["PIT", "MIA"], n), "split": split}
    )
    for name, column in zip(FEATURE_NAMES, features.T):
        meta[name] = column
    return meta.assign(kappa=kappa, rank=rank, stratum=strata(rank), source="")


META = scored_meta()


def test_build_manifest_contents() -> None:
    m = build_manifest(META, num_clients=6, alpha=0.5, seed=3, val_size=90, source=SOURCE)
    train = META[META["split"] == "train"]
    assert sorted(m.train_ids) == sorted(train["seq_id"])
    city_of = META.set_index("seq_id")["city"]
    assert all(city_of.loc[ids].eq(m.client_city[c]).all() for c, ids in m.clients.items())
    assert {k: len(v) for k, v in m.validation.items()} == {"E": 30, "M": 30, "H": 30}
    assert set(m.validation_ids) <= set(META.loc[META["split"] == "val", "seq_id"])
    # without a mixture the federated min/max of the clients' scenes reproduce the manifest's constants
    features = META.set_index("seq_id")[list(FEATURE_NAMES)]
    per_client = [NormConstants.from_features(features.loc[ids].to_numpy()) for ids in m.clients.values()]
    assert NormConstants.combine(per_client) == m.norm
    assert m == build_manifest(META, num_clients=6, alpha=0.5, seed=3, val_size=90, source=SOURCE)


def test_build_manifest_with_mixture() -> None:
    m = build_manifest(META, 4, None, seed=1, val_size=30, mixture=(0.5, 0.5, 0.0), source=SOURCE)
    stratum_of = META.set_index("seq_id")["stratum"]
    counts = stratum_of.loc[m.train_ids].value_counts()
    assert "E" not in counts and abs(counts["H"] - counts["M"]) <= 1
    assert m.mixture == (0.5, 0.5, 0.0)


def test_a_fixed_mixture_size_draws_that_many_and_the_largest_size_is_the_unfixed_draw() -> None:
    from fltp_flower.data.partition import PartitionError

    stratum_of = META.set_index("seq_id")["stratum"]
    largest = build_manifest(META, 4, None, seed=1, val_size=30, mixture=(0.25, 0.75, 0.0), source=SOURCE)
    size = len(largest.train_ids)
    same = build_manifest(META, 4, None, seed=1, val_size=30, mixture=(0.25, 0.75, 0.0), source=SOURCE,
                          mixture_size=size)
    assert same.clients == largest.clients and same.mixture_size == size  # a cell at its largest size is reused
    smaller = build_manifest(META, 4, None, seed=1, val_size=30, mixture=(0.25, 0.75, 0.0), source=SOURCE,
                             mixture_size=size // 2)
    counts = stratum_of.loc[smaller.train_ids].value_counts()
    assert len(smaller.train_ids) == size // 2 and "E" not in counts
    assert abs(counts["H"] - 0.25 * (size // 2)) <= 1 and abs(counts["M"] - 0.75 * (size // 2)) <= 1
    assert smaller.validation == largest.validation  # the validation set does not depend on the mixture
    with pytest.raises(PartitionError, match=f"mixture of {size + 1} scenes infeasible"):
        build_manifest(META, 4, None, seed=1, val_size=30, mixture=(0.25, 0.75, 0.0), source=SOURCE,
                       mixture_size=size + 1)
    with pytest.raises(ValueError, match="needs a mixture"):
        build_manifest(META, 4, None, seed=1, val_size=30, source=SOURCE, mixture_size=10)


def test_mixture_size_round_trips_is_optional_in_older_files_and_checked(tmp_path: Path) -> None:
    m = build_manifest(META, 4, None, seed=1, val_size=30, mixture=(0.5, 0.0, 0.5), source=SOURCE, mixture_size=99)
    write_manifest(m, tmp_path / "m.json")
    assert read_manifest(tmp_path / "m.json") == m and read_manifest(tmp_path / "m.json").mixture_size == 99
    older = m.to_dict()
    del older["mixture_size"]
    (tmp_path / "old.json").write_text(json.dumps(older))
    assert read_manifest(tmp_path / "old.json").mixture_size is None
    for bad in (0, -3, 2.5, "99", True):
        (tmp_path / "bad.json").write_text(json.dumps({**m.to_dict(), "mixture_size": bad}))
        with pytest.raises(DataError, match="mixture_size"):
            read_manifest(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text(json.dumps({**m.to_dict(), "mixture": None}))
    with pytest.raises(DataError, match="mixture_size"):
        read_manifest(tmp_path / "bad.json")


def test_manifest_round_trip(tmp_path: Path) -> None:
    m = build_manifest(META, 5, 0.1, seed=2, val_size=60, mixture=(0.25, 0.0, 0.75), source=SOURCE)
    path = tmp_path / "nested" / "manifest.json"
    write_manifest(m, path)
    back = read_manifest(path)
    assert back == m
    assert back.clients == m.clients and back.client_city == m.client_city and back.norm == m.norm
    np.testing.assert_array_equal(back.rank_edges, m.rank_edges)
    assert back.source == SOURCE and back.alpha == 0.1 and back.min_size == 2
    assert [p.name for p in path.parent.iterdir()] == ["manifest.json"]


def _good_dict() -> dict:
    return build_manifest(META, 3, None, seed=0, val_size=30, source=SOURCE).to_dict()


def _corrupt(edit) -> dict:
    data = _good_dict()
    edit(data)
    return data


BAD_MANIFESTS = {
    "missing key": lambda d: d.pop("norm"),
    "wrong version": lambda d: d.update(version=99),
    "seed not int": lambda d: d.update(seed="3"),
    "bool num_clients": lambda d: d.update(num_clients=True),
    "negative alpha": lambda d: d.update(alpha=-1.0),
    "bad source kind": lambda d: d["source"].update(kind="kitti"),
    "short rank edges": lambda d: d.update(rank_edges=d["rank_edges"][:5]),
    "descending edges": lambda d: d.update(rank_edges=d["rank_edges"][::-1]),
    "client ids not 0..C-1": lambda d: d["clients"].update({"7": d["clients"].pop("2")}),
    "non-integer client id": lambda d: d["clients"].update({"x": []}),
    "seq ids not strings": lambda d: d["clients"]["0"].append(5),
    "overlapping clients": lambda d: d["clients"]["1"].append(d["clients"]["0"][0]),
    "validation id in two strata": lambda d: d["validation"]["E"].append(d["validation"]["M"][0]),
    "validation strata": lambda d: d["validation"].pop("H"),
    "client_city mismatch": lambda d: d["client_city"].pop("0"),
    "bad norm": lambda d: d["norm"].update(fmin=[0, 0]),
    "bad mixture": lambda d: d.update(mixture=[0.5, 0.5]),
}


@pytest.mark.parametrize("problem", sorted(BAD_MANIFESTS))
def test_bad_manifest_raises_data_error(tmp_path: Path, problem: str) -> None:
    path = tmp_path / "m.json"
    path.write_text(json.dumps(_corrupt(BAD_MANIFESTS[problem])))
    with pytest.raises(DataError, match="m.json"):
        read_manifest(path)


def test_unreadable_manifest_files(tmp_path: Path) -> None:
    good = json.dumps(_good_dict())
    for name, text in (("partial.json", good[: len(good) // 2]), ("list.json", "[1, 2]"), ("empty.json", "")):
        (tmp_path / name).write_text(text)
        with pytest.raises(DataError, match=name):
            read_manifest(tmp_path / name)
    with pytest.raises(DataError, match="absent.json"):
        read_manifest(tmp_path / "absent.json")
    (tmp_path / "ok.json").write_text(good)
    assert read_manifest(tmp_path / "ok.json").to_dict() == json.loads(good)


def test_run_config_mixture_parses_and_keys_its_own_manifest(tmp_path: Path) -> None:
    from types import SimpleNamespace

    from fltp_flower.config import RunConfig
    from fltp_flower.corpus import manifest_path

    assert RunConfig().mixture_tuple() is None
    assert RunConfig(mixture="0.5,0.5,0").mixture_tuple() == (0.5, 0.5, 0.0)
    for bad in ("0.5,0.5", "a,b,c", "0.6,0.6,0", "-0.5,1,0.5"):
        with pytest.raises(ValueError, match="mixture"):
            RunConfig(mixture=bad).mixture_tuple()
    corpus = SimpleNamespace(work=tmp_path)
    plain = manifest_path(corpus, 10, 0.5, 0, 60)  # type: ignore[arg-type]
    mixed = manifest_path(corpus, 10, 0.5, 0, 60, (0.75, 0.25, 0.0))  # type: ignore[arg-type]
    assert plain != mixed and plain.parent == mixed.parent
    assert manifest_path(corpus, 10, 0.5, 0, 60, (0.75, 0.25, 0.0)) == mixed  # type: ignore[arg-type]
    fixed = manifest_path(corpus, 10, 0.5, 0, 60, (0.75, 0.25, 0.0), 480)  # type: ignore[arg-type]
    assert fixed not in (plain, mixed) and fixed.parent == mixed.parent


def test_run_config_mixture_size_is_a_scene_count_only_with_a_mixture() -> None:
    from fltp_flower.config import RunConfig

    assert RunConfig().mixture_scenes() is None
    assert RunConfig(mixture="0.5,0.5,0").mixture_scenes() is None  # 0: the largest the shares allow
    assert RunConfig(mixture="0.5,0.5,0", mixture_size=480).mixture_scenes() == 480
    assert RunConfig.from_flower({"mixture": "0.5,0.5,0", "mixture-size": 480}).mixture_scenes() == 480
    for bad in (RunConfig(mixture_size=480), RunConfig(mixture="0.5,0.5,0", mixture_size=-1)):
        with pytest.raises(ValueError, match="mixture-size"):
            bad.mixture_scenes()
