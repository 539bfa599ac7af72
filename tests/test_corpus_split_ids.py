"""A real Argoverse root reuses seq ids between its train and val folders (both have 1.csv, 2.csv, …): the
metadata, the manifest and the samples must keep the two files apart."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from support.sample_data import SAMPLE_CSVS

from fltp_flower.corpus import ensure_manifest, metadata, open_corpus, samples
from fltp_flower.data.complexity import scene_features
from fltp_flower.data.dataset import read_scene
from fltp_flower.data.manifest import read_manifest
from fltp_flower.models.registry import model_family


@pytest.fixture
def reused_ids_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    files = sorted(SAMPLE_CSVS.glob("*.csv"))
    if len(files) < 30:
        pytest.skip(f"real Argoverse sample CSVs absent ({SAMPLE_CSVS})")
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "home"))
    root = tmp_path / "argoverse"
    for split, chosen in (("train", files[:20]), ("val", files[20:30])):
        folder = root / split / "data"
        folder.mkdir(parents=True)
        for i, f in enumerate(chosen, start=1):  # numbered like the real dataset: 1.csv, 2.csv, ... per split
            shutil.copy(f, folder / f"{i}.csv")
    return root


def test_train_and_val_files_with_the_same_id_stay_apart(reused_ids_root: Path) -> None:
    corpus = open_corpus(str(reused_ids_root))
    meta = metadata(corpus)
    assert sorted(meta.groupby("split").size().items()) == [("train", 20), ("val", 10)]
    for split in ("train", "val"):  # each row's features are those of its own split's file
        row = meta[(meta["seq_id"] == "3") & (meta["split"] == split)].iloc[0]
        want = scene_features(read_scene(reused_ids_root / split / "data" / "3.csv", None))
        np.testing.assert_allclose(row[["t", "v", "d", "lambda"]].to_numpy(np.float64), want)

    manifest = ensure_manifest(corpus, num_clients=2, alpha=0.0, seed=0, val_size=10)
    assert sorted(manifest.train_ids, key=int) == [str(i) for i in range(1, 21)]
    assert sorted(manifest.validation_ids, key=int) == [str(i) for i in range(1, 11)]
    again = read_manifest(corpus.work / "manifests" / "c2-iid-s0-v10.json")
    assert again.validation == manifest.validation and again.clients == manifest.clients

    family = model_family("hivt-64")
    val = samples(corpus, family, ["3"], "val")[0]
    train = samples(corpus, family, ["3"], "train")[0]
    assert not np.array_equal(np.asarray(val["positions"]), np.asarray(train["positions"]))
    direct = family.featurize(read_scene(reused_ids_root / "val" / "data" / "3.csv", None))
    np.testing.assert_allclose(np.asarray(val["positions"]), np.asarray(direct["positions"]))
