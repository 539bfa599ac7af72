"""FeatureCache: round trip, invalidation (version, params, touched source), crash safety, concurrency."""

from __future__ import annotations

import functools
import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np
import pytest
from support.sample_data import SAMPLE_CSVS

from fltp_flower.data import cache as cache_mod
from fltp_flower.data.cache import FeatureCache
from fltp_flower.data.errors import DataError

CALLS: list[str] = []


def load_sample(path: Path, log: Path | None = None, delay: float = 0.0) -> dict:
    """A sample derived from the file's bytes (records the call in CALLS and, if given, in `log`)."""
    text = Path(path).read_text()
    if text.startswith("bad"):
        raise DataError(path, "bad content")
    CALLS.append(Path(path).name)
    if log is not None:
        with open(log, "a") as handle:
            handle.write(f"{Path(path).name}\n")
    time.sleep(delay)
    values = np.array([float(v) for v in text.split()], dtype=np.float32)
    return {"values": values, "mask": values > 1, "n": len(values), "name": Path(path).stem,
            "pairs": np.stack([np.arange(len(values)), np.arange(len(values))]).astype(np.int64)}


def make_sources(folder: Path, count: int) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        p = folder / f"{i:03d}.txt"
        p.write_text(" ".join(str(i + k) for k in range(i % 4 + 1)))
        paths.append(p)
    return paths


def items(paths: list[Path], **kw) -> list:
    return [(p, functools.partial(load_sample, p, **kw)) for p in paths]


def assert_matches(samples: list[dict], paths: list[Path]) -> None:
    assert len(samples) == len(paths)
    for s, p in zip(samples, paths):
        expected = np.array([float(v) for v in p.read_text().split()], dtype=np.float32)
        np.testing.assert_array_equal(s["values"], expected)
        assert s["values"].dtype == np.float32 and s["pairs"].dtype == np.int64
        assert s["name"] == p.stem and s["n"] == len(expected)


def test_build_then_get_round_trip_in_request_order(tmp_path: Path) -> None:
    paths = make_sources(tmp_path / "src", 7)
    c = FeatureCache(tmp_path / "cache", "toy", "1", {"radius": 50.0}, shard_size=3)
    c.build(items(paths))
    assert len(list(c.shard_dir.glob("*.pkl"))) == 3  # 3 + 3 + 1
    order = [paths[5], paths[0], paths[6], paths[2]]
    assert_matches(c.get(order), order)
    fresh = FeatureCache(tmp_path / "cache", "toy", "1", {"radius": 50.0})  # a new process would see the same
    assert_matches(fresh.get(paths), paths)
    assert fresh.missing(paths) == []


def test_version_params_and_touched_source_trigger_rebuild(tmp_path: Path) -> None:
    paths = make_sources(tmp_path / "src", 4)
    root = tmp_path / "cache"
    FeatureCache(root, "toy", "1", {"radius": 50.0}).build(items(paths))
    CALLS.clear()
    FeatureCache(root, "toy", "1", {"radius": 50.0}).build(items(paths))
    assert CALLS == []  # all reused
    for other in (FeatureCache(root, "toy", "2", {"radius": 50.0}), FeatureCache(root, "toy", "1", {"radius": 40.0})):
        assert other.missing(paths) == paths
        with pytest.raises(KeyError):
            other.get(paths[:1])
        other.build(items(paths))
        assert sorted(CALLS) == sorted(p.name for p in paths)
        CALLS.clear()
    c = FeatureCache(root, "toy", "1", {"radius": 50.0})
    st = paths[1].stat()
    paths[1].write_text("7 8 9")  # new content ...
    os.utime(paths[1], ns=(st.st_atime_ns, st.st_mtime_ns + 1000))  # ... and a new mtime
    assert c.missing(paths) == [paths[1]]
    with pytest.raises(KeyError, match="stale"):
        c.get([paths[1]])
    c.build(items(paths))
    assert CALLS == [paths[1].name]
    assert_matches(c.get(paths), paths)


def test_superseded_shard_is_deleted(tmp_path: Path) -> None:
    paths = make_sources(tmp_path / "src", 2)
    c = FeatureCache(tmp_path / "cache", "toy", "1", {}, shard_size=1)
    c.build(items(paths))
    before = set(c.shard_dir.glob("*.pkl"))
    os.utime(paths[0], ns=(0, paths[0].stat().st_mtime_ns + 5))
    c.build(items(paths))
    after = set(c.shard_dir.glob("*.pkl"))
    assert len(after) == 2 and len(before & after) == 1


def test_crash_mid_write_leaves_no_readable_partial_shard(tmp_path: Path, monkeypatch) -> None:
    paths = make_sources(tmp_path / "src", 3)
    c = FeatureCache(tmp_path / "cache", "toy", "1", {})

    def half_write(samples, handle):
        handle.write(b"\x80\x05partial")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(cache_mod, "_dump_samples", half_write)
    with pytest.raises(RuntimeError, match="disk on fire"):
        c.build(items(paths))
    assert [p.name for p in c.shard_dir.iterdir()] == []  # no shard, no manifest, no temp file
    assert FeatureCache(tmp_path / "cache", "toy", "1", {}).missing(paths) == paths
    monkeypatch.undo()
    c.build(items(paths))
    assert_matches(c.get(paths), paths)


def test_loader_errors_raise_or_are_reported(tmp_path: Path) -> None:
    paths = make_sources(tmp_path / "src", 3)
    paths[1].write_text("bad file")
    c = FeatureCache(tmp_path / "cache", "toy", "1", {})
    with pytest.raises(DataError, match="bad content"):
        c.build(items(paths))
    failures = c.build(items(paths), skip_errors=True)
    assert [f[0] for f in failures] == [str(paths[1])]
    assert c.missing(paths) == [paths[1]]
    assert_matches(c.get([paths[0], paths[2]]), [paths[0], paths[2]])


def test_corrupt_shard_is_a_data_error(tmp_path: Path) -> None:
    paths = make_sources(tmp_path / "src", 2)
    c = FeatureCache(tmp_path / "cache", "toy", "1", {})
    c.build(items(paths))
    shard = next(c.shard_dir.glob("*.pkl"))
    shard.write_bytes(shard.read_bytes()[:10])
    with pytest.raises(DataError, match="unreadable cache shard"):
        FeatureCache(tmp_path / "cache", "toy", "1", {}).get(paths)


def test_parallel_build_matches_serial(tmp_path: Path) -> None:
    paths = make_sources(tmp_path / "src", 9)
    c = FeatureCache(tmp_path / "cache", "toy", "1", {}, shard_size=4)
    CALLS.clear()
    c.build(items(paths), workers=2)
    assert CALLS == []  # the loaders ran in the worker processes
    assert_matches(c.get(paths), paths)


def _build_in_child(root: str, paths: list[Path], log: str, barrier) -> None:
    barrier.wait()
    FeatureCache(root, "toy", "1", {}, shard_size=3).build(items(paths, log=Path(log), delay=0.02))


def test_two_processes_building_concurrently_do_the_work_once(tmp_path: Path) -> None:
    paths = make_sources(tmp_path / "src", 10)
    log = tmp_path / "calls.log"
    ctx = mp.get_context("fork")
    barrier = ctx.Barrier(2)
    procs = [ctx.Process(target=_build_in_child, args=(str(tmp_path / "cache"), paths, str(log), barrier))
             for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0]
    assert sorted(log.read_text().split()) == sorted(p.name for p in paths)  # each built exactly once
    assert_matches(FeatureCache(tmp_path / "cache", "toy", "1", {}).get(paths), paths)


needs_csvs = pytest.mark.skipif(not SAMPLE_CSVS.is_dir(), reason="shared/data/argoverse sample CSVs not present")


def _grid_map(center: np.ndarray, half: float = 120.0, spacing: float = 40.0):
    """Straight 2-point-per-10 m lanes on a grid around `center` (a hand-placed map near the trajectories)."""
    from fltp_flower.data.scene import LaneMap

    lines = []
    for axis in (0, 1):
        for road in np.arange(-half, half + 1, spacing):
            for start in np.arange(-half, half, 30.0):
                pts = np.zeros((4, 2))
                pts[:, axis], pts[:, 1 - axis] = start + np.array([0, 10, 20, 30]), road
                lines.append(pts + center)
    n = len(lines)
    return LaneMap(np.arange(1, n + 1, dtype=np.int64), tuple(lines), np.arange(n) % 2 == 0,
                   (np.arange(n) % 3).astype(np.int8), np.arange(n) % 5 == 0, np.full(n, -1, np.int64),
                   np.full(n, -1, np.int64), ((),) * n, ((),) * n)


@needs_csvs
def test_prepare_samples_cached_equals_in_memory_with_a_map(tmp_path: Path) -> None:
    from fltp_flower.data.argoverse_v1 import read_sequence_csv, read_vector_map_xml, write_vector_map_xml
    from fltp_flower.data.dataset import feature_cache, prepare_samples
    from fltp_flower.data.hivt_features import hivt_sample

    files = sorted(SAMPLE_CSVS.glob("*.csv"))
    pit = [f for f in files if read_sequence_csv(f).city == "PIT"][:4]
    mia = next(f for f in files if read_sequence_csv(f).city == "MIA")
    scene = read_sequence_csv(pit[0])
    map_dir = tmp_path / "map_files"
    map_dir.mkdir()
    map_path = map_dir / "pruned_argoverse_PIT_10314_vector_map.xml"
    write_vector_map_xml(map_path, _grid_map(scene.positions[scene.av_index, 19]), city_id=10314)

    cache = feature_cache(tmp_path / "cache", map_dir=map_dir)
    cached = prepare_samples(pit, map_dir=map_dir, cache=cache)
    direct = hivt_sample(read_sequence_csv(pit[0], read_vector_map_xml(map_path, city="PIT")))
    assert len(direct["lane_vectors"]) > 0 and direct["lane_actor_index"].shape[1] > 0
    for key, value in direct.items():
        np.testing.assert_array_equal(cached[0][key], value, err_msg=key)
    in_memory = prepare_samples(pit, map_dir=map_dir)
    for a, b in zip(cached, in_memory):
        assert a["seq_id"] == b["seq_id"]
        np.testing.assert_array_equal(a["lane_actor_vectors"], b["lane_actor_vectors"])

    with pytest.raises(DataError, match="no vector map for city 'MIA'"):
        prepare_samples([mia], map_dir=map_dir, cache=cache)
    with pytest.warns(UserWarning, match="left out"):
        kept = prepare_samples([pit[1], mia, pit[2]], map_dir=map_dir, cache=cache, strict=False)
    assert [s["seq_id"] for s in kept] == [pit[1].stem, pit[2].stem]
    with pytest.raises(ValueError, match="do not match"):
        prepare_samples(pit, cache=cache)  # built for a map, asked without one
    os.utime(map_path, ns=(0, map_path.stat().st_mtime_ns + 1000))  # a changed map invalidates the cache
    assert feature_cache(tmp_path / "cache", map_dir=map_dir).missing(pit) == pit
