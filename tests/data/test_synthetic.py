"""The built-in synthetic city: determinism, file round trips, map sanity, traffic behaviour, scene properties."""

from __future__ import annotations

import multiprocessing
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from fltp_flower.data.argoverse_v1 import (
    find_map_files,
    iter_sequence_files,
    read_sequence_csv,
    read_vector_map_xml,
)
from fltp_flower.data.scene import NO_LANE, NUM_STEPS, Scene
from fltp_flower.data.synthetic import (
    CITIES,
    CITY_STYLES,
    GENERATOR_VERSION,
    INFO_FILE,
    PRESETS,
    VERSION_DIGESTS,
    city_network,
    dataset_digest,
    generate_dataset,
    generate_scenes,
    read_info,
)
from fltp_flower.data.synthetic.fingerprint import DIGEST_PRESET, DIGEST_SEED
from fltp_flower.data.synthetic.generate import chunk_scenes, plan_chunks
from fltp_flower.data.synthetic.roads import NetworkBuilder
from fltp_flower.data.synthetic.traffic import DT, VEHICLE_LENGTH, SimConfig, _Traffic

SPLITS = ("train", "val")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("tiny0")
    generate_dataset(root, preset=DIGEST_PRESET, seed=DIGEST_SEED)  # tiny, seed 0: also the pinned digest's
    return root


@pytest.fixture(scope="module")
def tiny_scenes(tiny) -> dict[str, list[Scene]]:
    """Scenes re-read from the tiny dataset's CSVs, by city."""
    out: dict[str, list[Scene]] = {city: [] for city in CITIES}
    for split in SPLITS:
        for path in iter_sequence_files(tiny, split):
            scene = read_sequence_csv(path)
            out[scene.city].append(scene)
    return out


# --------------------------------------------------------------------------------------- dataset files
def test_same_seed_gives_identical_bytes_for_any_worker_count(tiny, tmp_path):
    generate_dataset(tmp_path, preset="tiny", seed=0, workers=2)
    first, second = _files(tiny), _files(tmp_path)
    assert first.keys() == second.keys()
    assert [k for k in first if first[k] != second[k]] == []


def test_generator_version_names_what_it_writes(tiny):
    """Caches are reused by GENERATOR_VERSION alone: output that changes without a new version is stale data."""
    info = read_info(tiny)
    assert info is not None and info.digest == dataset_digest(tiny)  # synthetic.json records what was written
    assert dataset_digest(tiny) == VERSION_DIGESTS.get(GENERATOR_VERSION), (
        f"the synthetic city's files differ from what GENERATOR_VERSION {GENERATOR_VERSION} wrote when pinned: "
        "if the generator changed, bump GENERATOR_VERSION, record the new digest in VERSION_DIGESTS "
        "(fltp_flower/data/synthetic/fingerprint.py) and rebuild the shipped checkpoint (pretrained/README.md); "
        "if not, this platform or numpy version simulates another city (compare `fltp data generate` digests)")


def test_digest_ignores_last_bit_map_noise_but_not_changes(tiny, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny, copy)
    base = dataset_digest(copy)
    xml = min((copy / "map_files").glob("*.xml"))
    text = xml.read_text()
    match = re.search(r' x="([^"]+)"', text)
    assert match is not None
    x = float(match.group(1))

    def with_x(value: float) -> str:
        return digest_of(text[: match.start(1)] + repr(value) + text[match.end(1):])

    def digest_of(new_text: str) -> str:
        xml.write_text(new_text)
        return dataset_digest(copy)

    assert with_x(x + 1e-12) == base  # a last-bits difference, as between numpy's SIMD paths
    assert with_x(x + 1e-3) != base
    assert digest_of(text.replace(' y="', ' y="1', 1)) != base  # y as well
    assert digest_of(text.replace('id="', 'id="9', 1)) != base  # not only coordinates
    xml.write_text(text)
    csv = min((copy / "val" / "data").glob("*.csv"))
    csv.write_bytes(csv.read_bytes().replace(b"0", b"1", 1))
    assert dataset_digest(copy) != base
    csv.unlink()
    assert dataset_digest(copy) != base
    with pytest.raises(FileNotFoundError, match="no sequence CSVs"):
        dataset_digest(tmp_path / "empty")


def test_different_seed_gives_different_sequences(tiny, tmp_path):
    generate_dataset(tmp_path, preset="tiny", seed=1)
    first, second = _files(tiny), _files(tmp_path)
    csvs = [k for k in first if k.endswith(".csv")]
    assert csvs and set(csvs) == {k for k in second if k.endswith(".csv")}
    assert sum(first[k] != second[k] for k in csvs) == len(csvs)
    maps = [k for k in first if k.endswith(".xml")]
    assert all(first[k] == second[k] for k in maps)  # city geometry does not depend on the seed


def test_layout_and_info_counts(tiny):
    info = read_info(tiny)
    preset = PRESETS["tiny"]
    assert info is not None and (info.preset, info.seed) == ("tiny", 0)
    assert info.counts == {
        city: {"train": preset.train_per_city, "val": preset.val_per_city} for city in CITIES
    }
    maps = find_map_files(tiny / "map_files")
    assert set(maps) == set(CITIES)
    for city, path in maps.items():
        assert path.name == f"pruned_argoverse_{city}_{CITY_STYLES[city].city_id}_vector_map.xml"
    train = {int(p.stem) for p in iter_sequence_files(tiny, "train")}
    val = {int(p.stem) for p in iter_sequence_files(tiny, "val")}
    assert len(train) == info.total("train") and len(val) == info.total("val")
    assert not train & val


def test_complete_dataset_is_reused_and_incomplete_one_regenerated(tmp_path):
    generate_dataset(tmp_path, preset="tiny", seed=0)
    before = _files(tmp_path)
    marker = tmp_path / "train" / "data" / "1.csv"
    mtime = marker.stat().st_mtime_ns
    generate_dataset(tmp_path, preset="tiny", seed=0)
    assert marker.stat().st_mtime_ns == mtime  # complete: nothing rewritten
    (tmp_path / INFO_FILE).unlink()  # as if interrupted before the end
    marker.unlink()
    (tmp_path / "train" / "data" / "999999.csv").write_text("stale")
    torn = tmp_path / "val" / "data" / min(p.name for p in (tmp_path / "val" / "data").glob("*.csv"))
    torn.write_bytes(torn.read_bytes()[:100])  # a CSV cut off mid-write (they are written in place)
    generate_dataset(tmp_path, preset="tiny", seed=0)
    assert _files(tmp_path) == before
    mtime = marker.stat().st_mtime_ns
    info = (tmp_path / INFO_FILE).read_text()  # a synthetic.json from before digests were recorded
    (tmp_path / INFO_FILE).write_text(re.sub(r'\n  "digest": "[0-9a-f]*",', "", info))
    assert read_info(tmp_path).digest == ""  # type: ignore[union-attr]
    generate_dataset(tmp_path, preset="tiny", seed=0)
    assert marker.stat().st_mtime_ns != mtime and _files(tmp_path) == before  # regenerated, the same files


def _generate_tiny(root: str) -> None:
    """Child process: generate, then exit 3 unless the dataset is complete when the call returns."""
    info = generate_dataset(Path(root), preset="tiny", seed=0)
    files = sum(len(iter_sequence_files(root, split)) for split in SPLITS)
    if read_info(root) != info or files != info.total("train") + info.total("val"):
        raise SystemExit(3)


def test_concurrent_callers_produce_one_complete_dataset(tiny, tmp_path):
    context = multiprocessing.get_context(
        "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    )
    procs = [context.Process(target=_generate_tiny, args=(str(tmp_path),)) for _ in range(2)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(120)
    assert [proc.exitcode for proc in procs] == [0, 0]
    assert _files(tmp_path) == _files(tiny)


def test_refuses_to_overwrite_a_folder_that_is_not_synthetic(tmp_path):
    (tmp_path / "train" / "data").mkdir(parents=True)
    real = tmp_path / "train" / "data" / "7.csv"
    real.write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n")
    with pytest.raises(FileExistsError):
        generate_dataset(tmp_path, preset="tiny", seed=0)
    assert real.exists()


def test_files_read_back_as_the_in_memory_scenes(tiny):
    maps = {city: read_vector_map_xml(path) for city, path in find_map_files(tiny / "map_files").items()}
    chunks = plan_chunks(PRESETS["tiny"], seed=0)
    for spec in (chunks[0], chunks[-1]):
        for scene in chunk_scenes(spec)[:10]:
            path = tiny / spec.split / "data" / f"{scene.seq_id}.csv"
            back = read_sequence_csv(path, maps[scene.city])
            assert back.city == scene.city
            assert back.track_ids.tolist() == scene.track_ids.tolist()
            assert back.object_types.tolist() == scene.object_types.tolist()
            assert (back.agent_index, back.av_index) == (scene.agent_index, scene.av_index)
            np.testing.assert_array_equal(back.valid, scene.valid)
            np.testing.assert_allclose(back.positions, scene.positions, rtol=0, atol=1e-9)
            np.testing.assert_allclose(back.timestamps, scene.timestamps, rtol=0, atol=1e-6)
            np.testing.assert_array_equal(back.lanes.lane_ids, scene.lanes.lane_ids)


def test_map_file_reads_back_as_the_network(tiny):
    for city, path in find_map_files(tiny / "map_files").items():
        lanes, back = city_network(city).lanes, read_vector_map_xml(path).lanes
        np.testing.assert_array_equal(back.lane_ids, lanes.lane_ids)
        for name in (
            "is_intersection",
            "turn_direction",
            "has_traffic_control",
            "left_neighbor",
            "right_neighbor",
        ):
            np.testing.assert_array_equal(getattr(back, name), getattr(lanes, name), err_msg=name)
        assert back.predecessors == lanes.predecessors and back.successors == lanes.successors
        for a, b in zip(back.centerlines, lanes.centerlines):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


# --------------------------------------------------------------------------------------------- maps
@pytest.mark.parametrize("city", CITIES)
def test_map_topology_is_consistent(city):
    lanes = city_network(city).lanes
    ids = lanes.lane_ids.tolist()
    row = {lane_id: r for r, lane_id in enumerate(ids)}
    assert len(row) == len(ids)
    assert all(len(c) == 10 for c in lanes.centerlines)
    for r, lane_id in enumerate(ids):
        for succ in lanes.successors[r]:
            assert lane_id in lanes.predecessors[row[succ]]
            # successor starts where this lane ends
            assert np.linalg.norm(lanes.centerlines[r][-1] - lanes.centerlines[row[succ]][0]) < 1e-6
        for pred in lanes.predecessors[r]:
            assert lane_id in lanes.successors[row[pred]]
        right, left = int(lanes.right_neighbor[r]), int(lanes.left_neighbor[r])
        if right != NO_LANE:
            assert int(lanes.left_neighbor[row[right]]) == lane_id
            gap = np.linalg.norm(lanes.centerlines[r] - lanes.centerlines[row[right]], axis=1)
            np.testing.assert_allclose(gap, 3.5, atol=1e-6)  # parallel, one lane width apart
            # the right neighbour is on the right: cross(direction, offset) < 0
            d = lanes.centerlines[r][-1] - lanes.centerlines[r][0]
            o = lanes.centerlines[row[right]][0] - lanes.centerlines[r][0]
            assert d[0] * o[1] - d[1] * o[0] < 0
        if left != NO_LANE:
            assert int(lanes.right_neighbor[row[left]]) == lane_id


def test_city_characters_differ():
    urban, suburb = city_network("URBAN").lanes, city_network("SUBURB").lanes
    inter_u = urban.is_intersection
    assert inter_u.any() and urban.has_traffic_control[inter_u].all()
    assert {1, 2} <= set(urban.turn_direction[inter_u].tolist())
    assert (urban.turn_direction[~inter_u] == 0).all()
    inter_s = suburb.is_intersection
    assert inter_s.any() and not suburb.has_traffic_control[inter_s].all()  # fewer signals
    assert city_network("SUBURB").speed_limit.max() > city_network("URBAN").speed_limit.max()
    merges = [r for r, p in enumerate(suburb.predecessors) if len(p) >= 2 and not inter_s[r]]
    assert merges  # lanes joined by a ramp or a junction


# ------------------------------------------------------------------------------------------- traffic
def _corridor(timing: tuple[float, float, float]):
    """A straight 2-lane road west->east through one signalised T-junction at x = 200 (side road north)."""
    b = NetworkBuilder("TEST", lane_id_base=1000)
    west, mid, east = b.node(0, 0, "end"), b.node(200, 0, "signal", timing=timing), b.node(400, 0, "end")
    b.road(west, mid, (2, 2), speed=12.0)
    b.road(mid, east, (2, 2), speed=12.0)
    b.road(mid, b.node(200, 150, "end"), (1, 1), speed=8.0, minor=True)
    return b.build()


def _one_vehicle(net, style_city: str = "URBAN", speed: float = 10.0) -> _Traffic:
    cfg = SimConfig(warmup_s=0, record_s=0, max_vehicles=4, density=0.0, inflow=0.0)
    traffic = _Traffic(net, CITY_STYLES[style_city], cfg, np.random.default_rng(0))
    entry = int(np.flatnonzero([net.points[r, 0, 0] < 1 for r in net.entry_rows])[0])
    traffic.lane[0], traffic.s[0] = net.entry_rows[entry], 0.0
    traffic._new_drivers(np.array([0]))
    traffic.speed[0] = speed
    traffic.cooldown[:] = 1e9  # no lane changes: the tests follow one lane
    return traffic


def test_vehicle_stops_before_a_red_light_and_goes_on_green():
    net = _corridor(timing=(100.0, 0.0, 0.5))
    traffic = _one_vehicle(net)
    traffic.signal_offset[:] = 60.0  # tau = 60 s: phase 1 (side road) green, the main road red
    for _ in range(int(25 / DT)):
        traffic.step()
    waiting = int(traffic.lane[0])
    assert traffic.speed[0] < 0.1
    assert not net.lanes.is_intersection[waiting]
    assert int(net.signal_node[net.successor_rows[waiting, 0]]) == 0  # waiting at the junction entry
    assert net.length[waiting] - 4.0 < traffic.s[0] <= net.length[waiting]  # just before the stop line
    traffic.signal_offset[:] = -traffic.time  # tau = 0 now: main road green
    for _ in range(int(8 / DT)):
        traffic.step()
    assert int(traffic.lane[0]) != waiting and traffic.speed[0] > 1.0


def test_follower_keeps_a_gap_behind_a_stopped_vehicle():
    net = _corridor(timing=(100.0, 0.0, 1.0))
    traffic = _one_vehicle(net, speed=12.0)
    lane0 = int(traffic.lane[0])
    traffic.lane[1], traffic.s[1] = lane0 + 3, 5.0  # a vehicle 3 segments ahead on the same lane
    traffic._new_drivers(np.array([1]))
    gaps = []
    for _ in range(int(20 / DT)):
        traffic.step()
        traffic.lane[1], traffic.s[1], traffic.speed[1] = lane0 + 3, 5.0, 0.0  # held in place
        xy = traffic.positions()
        gaps.append(float(np.linalg.norm(xy[1] - xy[0])))
    assert min(gaps) > VEHICLE_LENGTH + 1.0  # never runs into it
    assert traffic.speed[0] < 0.1 and gaps[-1] < VEHICLE_LENGTH + 4.0  # and closes up behind it


# -------------------------------------------------------------------------------------------- scenes
def test_scene_tracks_are_argoverse_like(tiny_scenes):
    fragments = 0
    for scenes in tiny_scenes.values():
        for scene in scenes:
            assert scene.valid[scene.agent_index].all() and scene.valid[scene.av_index].all()
            assert (scene.object_types == "AGENT").sum() == 1 and (scene.object_types == "AV").sum() == 1
            # 10 Hz with a few ms of jitter per timestamp (clipped to +-30 ms), as in the real v1.1 logs
            np.testing.assert_allclose(np.diff(scene.timestamps), 0.1, atol=0.061)
            both = scene.valid[:, 1:] & scene.valid[:, :-1]
            step = np.linalg.norm(np.diff(scene.positions, axis=1), axis=2)[both]
            # no teleports: < 10 m even where a fast track catches up after the tracker held it 3 steps
            assert step.max() < 10.0
            fragments += int((~scene.valid.all(1)).sum())
    assert fragments > 0


def _heading_change(track: np.ndarray) -> float:
    """Net heading change (rad, counter-clockwise positive) of a (T, 2) track over its moving steps."""
    steps = np.diff(track, axis=0)
    moving = np.linalg.norm(steps, axis=1) > 0.3
    if moving.sum() < 2:
        return 0.0
    heading = np.unwrap(np.arctan2(steps[moving, 1], steps[moving, 0]))
    return float(heading[-1] - heading[0])


def test_focal_agents_turn_both_ways_and_suburb_is_faster(tiny_scenes):
    change = np.array([_heading_change(s.focal_track) for sc in tiny_scenes.values() for s in sc])
    assert (change > np.pi / 3).sum() >= 2 and (change < -np.pi / 3).sum() >= 2
    speed = {
        city: np.mean([np.linalg.norm(np.diff(s.focal_track, axis=0), axis=1).sum() / 4.9 for s in sc])
        for city, sc in tiny_scenes.items()
    }
    assert speed["SUBURB"] > speed["URBAN"] + 2.0
    assert max(s.num_agents for s in tiny_scenes["URBAN"]) > 2 * min(
        s.num_agents for s in tiny_scenes["URBAN"]
    )


def test_generate_scenes_in_memory_is_deterministic():
    first, again = generate_scenes("URBAN", 6, seed=3), generate_scenes("URBAN", 6, seed=3)
    other = generate_scenes("URBAN", 6, seed=4)
    assert [s.seq_id for s in first] == [str(i) for i in range(1, 7)]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.positions, b.positions)
        assert a.track_ids.tolist() == b.track_ids.tolist()
    assert not np.array_equal(
        first[0].positions[first[0].agent_index], other[0].positions[other[0].agent_index]
    )
    assert all(len(s.lanes) > 0 and s.positions.shape[1] == NUM_STEPS for s in first)


def test_unknown_names_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="preset"):
        generate_dataset(tmp_path, preset="huge")
    with pytest.raises(ValueError, match="city"):
        generate_scenes("PIT", 3)
