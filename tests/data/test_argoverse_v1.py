"""Argoverse v1 readers/writers on the 46 real sample CSVs, hand-made CSVs and hand-made vector maps."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fltp_flower.data.argoverse_v1 import (
    VectorMap,
    find_map_files,
    iter_sequence_files,
    read_sequence_csv,
    read_vector_map_xml,
    write_sequence_csv,
    write_vector_map_xml,
)
from fltp_flower.data.errors import DataError
from fltp_flower.data.scene import NO_LANE, NUM_STEPS, LaneMap

HAND_MAP = """<?xml version="1.0" encoding="utf-8"?>
<ROOT>
  <node id="10" x="0.0" y="0.0" />
  <node id="11" x="5.0" y="0.0" height="1.5" />
  <node id="12" x="10.0" y="0.0" />
  <node id="20" x="10.0" y="0.0" />
  <node id="21" x="20.0" y="10.0" />
  <way lane_id="100">
    <tag k="has_traffic_control" v="True" />
    <tag k="turn_direction" v="NONE" />
    <tag k="is_intersection" v="False" />
    <tag k="l_neighbor_id" v="None" />
    <tag k="r_neighbor_id" v="300" />
    <nd ref="10" /><nd ref="11" /><nd ref="12" />
    <tag k="predecessor" v="7" />
    <tag k="predecessor" v="8" />
    <tag k="successor" v="200" />
  </way>
  <way lane_id="200">
    <tag k="has_traffic_control" v="False" />
    <tag k="turn_direction" v="LEFT" />
    <tag k="is_intersection" v="True" />
    <tag k="l_neighbor_id" v="100" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="20" /><nd ref="21" />
    <tag k="predecessor" v="100" />
  </way>
</ROOT>
"""


def _lane_maps_equal(a: LaneMap, b: LaneMap) -> None:
    assert np.array_equal(a.lane_ids, b.lane_ids)
    assert len(a.centerlines) == len(b.centerlines)
    for ca, cb in zip(a.centerlines, b.centerlines):
        assert np.array_equal(ca, cb)
    for name in ("is_intersection", "turn_direction", "has_traffic_control", "left_neighbor", "right_neighbor"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert getattr(a, name).dtype == getattr(b, name).dtype, name
    assert a.predecessors == b.predecessors and a.successors == b.successors


def _lanes(lines: list[list[tuple[float, float]]]) -> LaneMap:
    n = len(lines)
    return LaneMap(lane_ids=np.arange(1, n + 1, dtype=np.int64),
                   centerlines=tuple(np.array(c, np.float64) for c in lines),
                   is_intersection=np.zeros(n, bool), turn_direction=np.zeros(n, np.int8),
                   has_traffic_control=np.zeros(n, bool), left_neighbor=np.full(n, NO_LANE, np.int64),
                   right_neighbor=np.full(n, NO_LANE, np.int64), predecessors=((),) * n, successors=((),) * n)


def test_every_real_csv_parses_and_matches_an_independent_csv_read(argoverse_csvs: list[Path]) -> None:
    assert len(argoverse_csvs) == 46
    for path in argoverse_csvs:
        with open(path, newline="") as handle:
            rows = list(csv.DictReader(handle))
        scene = read_sequence_csv(path)
        first_seen = list(dict.fromkeys(r["TRACK_ID"] for r in rows))
        stamps = sorted({float(r["TIMESTAMP"]) for r in rows})
        assert scene.seq_id == path.stem and scene.city in {"MIA", "PIT"}
        assert scene.timestamps.shape == (NUM_STEPS,) and len(stamps) == NUM_STEPS
        assert scene.num_agents == len(first_seen) and list(scene.track_ids) == first_seen
        assert list(scene.object_types).count("AGENT") == 1 and list(scene.object_types).count("AV") == 1
        assert scene.object_types[scene.agent_index] == "AGENT" and scene.object_types[scene.av_index] == "AV"
        assert scene.valid[scene.agent_index].all() and scene.valid.sum() == len(rows)
        for r in rows[:: max(1, len(rows) // 40)]:  # spot-check the scatter into the (N, T) grid
            n, t = first_seen.index(r["TRACK_ID"]), stamps.index(float(r["TIMESTAMP"]))
            assert scene.valid[n, t]
            assert tuple(scene.positions[n, t]) == (float(r["X"]), float(r["Y"]))
        assert not scene.positions[~scene.valid].any()


def test_write_then_read_real_csvs_is_identical(argoverse_csvs: list[Path], tmp_path: Path) -> None:
    for path in argoverse_csvs:
        scene = read_sequence_csv(path)
        out = tmp_path / path.name
        write_sequence_csv(out, scene)
        again = read_sequence_csv(out)
        for name in ("timestamps", "track_ids", "object_types", "positions", "valid"):
            assert np.array_equal(getattr(again, name), getattr(scene, name)), (path.name, name)
        assert (again.city, again.agent_index, again.av_index) == (scene.city, scene.agent_index, scene.av_index)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in argoverse_csvs)  # no temp files


def test_written_rows_are_sorted_by_timestamp_then_track_order(tmp_path: Path, scene_factory) -> None:
    valid = np.ones((3, NUM_STEPS), bool)
    valid[2, :5] = False
    rng = np.random.default_rng(0)  # random walks (~1.4 m per 0.1 s step) from random starts
    positions = rng.normal(size=(3, 1, 2)) * 100 + np.cumsum(rng.normal(size=(3, NUM_STEPS, 2)), axis=1)
    scene = scene_factory(positions, valid)
    out = tmp_path / "s.csv"
    out.write_text("stale content")
    write_sequence_csv(out, scene)
    with open(out, newline="") as handle:
        rows = list(csv.DictReader(handle))
    expected = [(t, f"t{n}") for t in range(NUM_STEPS) for n in range(3) if valid[n, t]]
    assert [(scene.timestamps.tolist().index(float(r["TIMESTAMP"])), r["TRACK_ID"]) for r in rows] == expected
    assert [r["OBJECT_TYPE"] for r in rows[:2]] == ["AGENT", "AV"] and {r["CITY_NAME"] for r in rows} == {"PIT"}
    written = np.array([[float(r["X"]), float(r["Y"])] for r in rows])
    assert np.array_equal(written, positions.transpose(1, 0, 2)[valid.T])  # exact digits, not rounded
    again = read_sequence_csv(out)
    assert np.array_equal(again.positions, scene.positions) and np.array_equal(again.valid, valid)
    assert [p.name for p in tmp_path.iterdir()] == ["s.csv"]
    bad = replace(scene, track_ids=np.array(["a,b", "t1", "t2"]))
    with pytest.raises(ValueError, match="comma"):
        write_sequence_csv(tmp_path / "bad.csv", bad)


def test_hand_made_xml_map_parses_to_the_expected_lanes(tmp_path: Path) -> None:
    path = tmp_path / "pruned_argoverse_PIT_10314_vector_map.xml"
    path.write_text(HAND_MAP)
    vmap = read_vector_map_xml(path)
    assert vmap.city == "PIT" and vmap.source == str(path)
    lanes = vmap.lanes
    assert lanes.lane_ids.tolist() == [100, 200]
    assert np.array_equal(lanes.centerlines[0], [[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])
    assert np.array_equal(lanes.centerlines[1], [[10.0, 0.0], [20.0, 10.0]])
    assert lanes.has_traffic_control.tolist() == [True, False]
    assert lanes.is_intersection.tolist() == [False, True]
    assert lanes.turn_direction.tolist() == [0, 1]
    assert lanes.left_neighbor.tolist() == [NO_LANE, 100] and lanes.right_neighbor.tolist() == [300, NO_LANE]
    assert lanes.predecessors == ((7, 8), (100,)) and lanes.successors == ((200,), ())
    assert vmap.row_of(200) == 1 and vmap.row_of(100) == 0
    with pytest.raises(KeyError):
        vmap.row_of(999)
    assert read_vector_map_xml(path, city="XYZ").city == "XYZ"


def test_xml_map_write_read_round_trip(tmp_path: Path) -> None:
    src = tmp_path / "pruned_argoverse_PIT_10314_vector_map.xml"
    src.write_text(HAND_MAP)
    lanes = read_vector_map_xml(src).lanes
    out = tmp_path / "pruned_argoverse_MIA_10316_vector_map.xml"
    write_vector_map_xml(out, lanes, city_id=10316)
    again = read_vector_map_xml(out)
    assert again.city == "MIA"
    _lane_maps_equal(again.lanes, lanes)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.lists(st.tuples(st.floats(-1e5, 1e5), st.floats(-1e5, 1e5)), min_size=2, max_size=6),
                          st.booleans(), st.integers(0, 2), st.booleans(), st.integers(-1, 50),
                          st.lists(st.integers(0, 10**9), max_size=3)), max_size=6))
def test_xml_round_trip_property(tmp_path_factory, lanes_spec) -> None:
    n = len(lanes_spec)
    lanes = LaneMap(
        lane_ids=np.arange(n, dtype=np.int64) * 7 + 3,
        centerlines=tuple(np.array(s[0], np.float64) for s in lanes_spec),
        is_intersection=np.array([s[1] for s in lanes_spec], bool),
        turn_direction=np.array([s[2] for s in lanes_spec], np.int8),
        has_traffic_control=np.array([s[3] for s in lanes_spec], bool),
        left_neighbor=np.array([s[4] for s in lanes_spec], np.int64),
        right_neighbor=np.array([-s[4] if s[4] > 0 else NO_LANE for s in lanes_spec], np.int64),
        predecessors=tuple(tuple(s[5]) for s in lanes_spec), successors=tuple(tuple(s[5][::-1]) for s in lanes_spec))
    out = tmp_path_factory.mktemp("xml") / "pruned_argoverse_PIT_1_vector_map.xml"
    write_vector_map_xml(out, lanes)
    _lane_maps_equal(read_vector_map_xml(out).lanes, lanes)


def test_lanes_in_bbox_and_lanes_within_on_a_hand_layout() -> None:
    # lane 1: (0,0)-(10,0); lane 2: (20,0)-(20,10); lane 3: (100,100)-(110,100); bboxes buffered by 1.9 m
    vmap = VectorMap("PIT", _lanes([[(0, 0), (10, 0)], [(20, 0), (20, 10)], [(100, 100), (110, 100)]]))
    assert vmap.lanes_in_bbox(11.0, -1.0, 17.0, 1.0).tolist() == [0]  # lane 1 reaches x = 11.9
    assert vmap.lanes_in_bbox(12.5, -1.0, 18.5, 1.0).tolist() == [1]  # lane 2 starts at x = 18.1
    assert vmap.lanes_in_bbox(12.5, -1.0, 18.0, 1.0).tolist() == []
    assert vmap.lanes_in_bbox(-50, -50, 200, 200).tolist() == [0, 1, 2]
    assert vmap.lanes_in_bbox(21.0, 11.5, 30.0, 20.0).tolist() == [1]  # corner overlap via buffer (y 11.9)
    assert vmap.lanes_within(np.array([[14.0, 0.0]]), 4.5).tolist() == [0]  # (10,0) at 4; (20,0) at 6
    assert vmap.lanes_within(np.array([[14.0, 0.0]]), 6.5).tolist() == [0, 1]
    assert vmap.lanes_within(np.array([[5.0, 1.0]]), 2.0).tolist() == []  # centerline points only
    assert vmap.lanes_within(np.array([[14.0, 0.0], [105.0, 101.0]]), 5.2).tolist() == [0, 2]
    assert vmap.lanes_within(np.zeros((0, 2)), 10.0).tolist() == []
    empty = VectorMap("PIT", LaneMap.empty())
    assert empty.lanes_in_bbox(0, 0, 1, 1).size == 0 and empty.lanes_within(np.zeros((1, 2)), 5.0).size == 0


def test_read_with_a_map_keeps_lanes_near_the_tracks(tmp_path: Path, scene_factory) -> None:
    positions = np.zeros((2, NUM_STEPS, 2))
    positions[0, :, 0] = np.linspace(0.0, 10.0, NUM_STEPS)  # all tracks inside [0,10] x [0,10]
    positions[1, :, 1] = np.linspace(0.0, 10.0, NUM_STEPS)
    path = tmp_path / "42.csv"
    write_sequence_csv(path, scene_factory(positions, np.ones((2, NUM_STEPS), bool)))
    # bbox with margin 100: [-100, 110]^2; lane bboxes are buffered by 1.9 m
    lanes = _lanes([[(50, 50), (60, 50)], [(500, 0), (510, 0)], [(111.5, 0), (120, 0)], [(0, -113), (5, -113)]])
    scene = read_sequence_csv(path, VectorMap("PIT", lanes), lane_margin=100.0)
    assert scene.lanes.lane_ids.tolist() == [1, 3]
    assert read_sequence_csv(path, VectorMap("PIT", lanes), lane_margin=1000.0).lanes.lane_ids.tolist() == [1, 2, 3, 4]
    assert len(read_sequence_csv(path).lanes) == 0
    by_city = {"MIA": VectorMap("MIA", LaneMap.empty()), "PIT": VectorMap("PIT", lanes)}
    assert read_sequence_csv(path, by_city).lanes.lane_ids.tolist() == [1, 3]
    with pytest.raises(DataError, match="42.csv.*no vector map for city PIT"):
        read_sequence_csv(path, {"MIA": by_city["MIA"]})
    with pytest.raises(DataError, match="42.csv.*city PIT.*MIA"):
        read_sequence_csv(path, VectorMap("MIA", lanes))


def test_dataset_layout_helpers(tmp_path: Path) -> None:
    data = tmp_path / "train" / "data"
    data.mkdir(parents=True)
    for stem in ("10", "2", "1"):
        (data / f"{stem}.csv").write_text("")
    assert [p.name for p in iter_sequence_files(tmp_path, "train")] == ["1.csv", "2.csv", "10.csv"]
    (data / "b.csv").write_text("")
    assert [p.name for p in iter_sequence_files(tmp_path, "train")] == ["1.csv", "10.csv", "2.csv", "b.csv"]
    with pytest.raises(DataError, match="val"):
        iter_sequence_files(tmp_path, "val")
    maps = tmp_path / "map_files"
    maps.mkdir()
    for name in ("pruned_argoverse_MIA_10316_vector_map.xml", "pruned_argoverse_PIT_10314_vector_map.xml",
                 "MIA_10316_halluc_bbox_table.npy"):
        (maps / name).write_text("")
    assert {c: p.name for c, p in find_map_files(maps).items()} == {
        "MIA": "pruned_argoverse_MIA_10316_vector_map.xml", "PIT": "pruned_argoverse_PIT_10314_vector_map.xml"}
