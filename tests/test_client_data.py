"""What a ClientApp loads: its vehicle's own data folder (real Argoverse CSVs, one of them broken) and the
complexity features it reports, which must be those of exactly the scenes it trains on."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from support.sample_data import SAMPLE_CSVS

from fltp_flower.clientapp.data import load_client_data
from fltp_flower.config import RunConfig
from fltp_flower.corpus import open_corpus
from fltp_flower.data.complexity import features_table
from fltp_flower.data.dataset import read_scene


@pytest.fixture
def vehicle_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    files = sorted(SAMPLE_CSVS.glob("*.csv"))[:6]
    if not files:
        pytest.skip(f"real Argoverse sample CSVs absent ({SAMPLE_CSVS})")
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "home"))
    root = tmp_path / "vehicle"
    (root / "train" / "data").mkdir(parents=True)
    for f in files:
        shutil.copy(f, root / "train" / "data" / f.name)
    (root / "train" / "data" / "broken.csv").write_text("TIMESTAMP,TRACK_ID\n1,2\n")
    return root


def test_own_data_folder_features_match_the_scenes_and_skip_the_bad_file(vehicle_dir: Path) -> None:
    with pytest.warns(UserWarning, match=r"left out .*broken\.csv: missing column"):
        data = load_client_data({"data-dir": str(vehicle_dir), "client-id": 7}, RunConfig(data=str(vehicle_dir)))
    good = sorted(p for p in (vehicle_dir / "train" / "data").glob("*.csv") if p.stem != "broken")
    scenes = [read_scene(p, None) for p in good]
    assert data.client_id == 7
    assert len(data.samples) == len(good)
    assert data.city == scenes[0].city
    got = data.features[np.lexsort(data.features.T[::-1])]
    want = features_table(scenes)
    np.testing.assert_allclose(got, want[np.lexsort(want.T[::-1])])
    report = (open_corpus(str(vehicle_dir)).work / "ingest-report.txt").read_text()
    assert "broken.csv" in report


def test_query_sample_is_fixed_per_client_and_covers_all_when_large() -> None:
    from fltp_flower.clientapp.app import query_sample

    a = query_sample(40, 8, seed=1, client_id=3)
    assert a is not None and a.shape == (8,) and np.all(np.diff(a) > 0) and a.max() < 40
    assert np.array_equal(a, query_sample(40, 8, seed=1, client_id=3))  # every round the same scenes
    assert not np.array_equal(a, query_sample(40, 8, seed=1, client_id=4))
    assert not np.array_equal(a, query_sample(40, 8, seed=2, client_id=3))
    assert query_sample(40, 0, 1, 3) is None and query_sample(40, 40, 1, 3) is None  # all scenes


def test_a_process_keeps_only_the_last_clients_it_served(vehicle_dir: Path, tmp_path: Path) -> None:
    from fltp_flower.clientapp import data as client_data

    cfg = RunConfig(data=str(vehicle_dir))
    nodes = [{"data-dir": str(vehicle_dir), "client-id": c} for c in range(4)]
    client_data._LOADED.clear()
    with pytest.warns(UserWarning):
        first = load_client_data(nodes[0], cfg)
    assert load_client_data(nodes[0], cfg) is first  # cached
    for node in nodes[1:]:
        load_client_data(node, cfg)
    assert len(client_data._LOADED) == client_data.CACHED_CLIENTS
    assert [k[1] for k in client_data._LOADED] == [tuple(sorted(n.items())) for n in nodes[-client_data.CACHED_CLIENTS:]]
    again = load_client_data(nodes[0], cfg)  # dropped, so read again (through the on-disk cache)
    assert again is not first and again.client_id == 0 and len(again.samples) == len(first.samples)
