"""AV2 scenario/map reader on the real sample scenario and the 4 extra log maps, plus hand-made geometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from fltp_flower.data.argoverse_v2 import (
    heading_change_deg,
    read_av2_map_json,
    read_av2_scenario,
    resample_polyline,
    turn_direction_code,
)
from fltp_flower.data.scene import NUM_STEPS


def _raw(scenario_dir: Path) -> dict[str, np.ndarray]:
    table = pq.read_table(next(scenario_dir.glob("scenario_*.parquet")))
    return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}


def test_real_scenario_loads_with_the_v1_window(av2_scenario_dir: Path) -> None:
    raw = _raw(av2_scenario_dir)
    assert len(set(raw["track_id"].tolist())) == 58
    scene = read_av2_scenario(av2_scenario_dir)
    assert scene.city == "austin" and scene.seq_id == av2_scenario_dir.name
    assert scene.positions.shape == (scene.num_agents, NUM_STEPS, 2) and scene.timestamps.shape == (NUM_STEPS,)
    focal = str(raw["focal_track_id"][0])
    assert scene.track_ids[scene.agent_index] == focal and scene.object_types[scene.agent_index] == "AGENT"
    assert scene.track_ids[scene.av_index] == "AV" and scene.object_types[scene.av_index] == "AV"
    assert scene.valid[scene.agent_index].all()
    assert (scene.object_types == "AGENT").sum() == 1 and (scene.object_types == "AV").sum() == 1
    # tracks kept = exactly those with a row in timesteps 30..79
    in_window = (raw["timestep"] >= 30) & (raw["timestep"] < 80)
    assert set(scene.track_ids.tolist()) == set(raw["track_id"][in_window].tolist())
    # scene step 19 is AV2 timestep 49 (last observed), step 0 is timestep 30
    for n, track in enumerate(scene.track_ids.tolist()):
        rows = np.flatnonzero((raw["track_id"] == track) & in_window)
        assert scene.valid[n].sum() == rows.size
        for step, x, y in zip(raw["timestep"][rows], raw["position_x"][rows], raw["position_y"][rows]):
            assert tuple(scene.positions[n, step - 30]) == (x, y)
    focal_rows = raw["track_id"] == focal
    at_49 = np.flatnonzero(focal_rows & (raw["timestep"] == 49))[0]
    assert raw["observed"][at_49] and not raw["observed"][np.flatnonzero(focal_rows & (raw["timestep"] == 50))[0]]
    assert scene.positions[scene.agent_index, 19, 0] == raw["position_x"][at_49]
    assert np.allclose(np.diff(scene.timestamps), 0.1, atol=1e-6)
    assert scene.timestamps[0] == pytest.approx(raw["start_timestamp"][0] / 1e9 + 3.0, abs=1e-6)
    # lanes: the whole 71-lane archive, each with >= 2 points
    assert len(scene.lanes) == 71 and all(c.shape[0] >= 2 and c.shape[1] == 2 for c in scene.lanes.centerlines)
    assert not scene.lanes.has_traffic_control.any()
    ids = set(scene.lanes.lane_ids.tolist())
    assert any(p in ids for preds in scene.lanes.predecessors for p in preds)  # the lane graph is connected


def test_lane_margin_keeps_a_subset_near_the_tracks(av2_scenario_dir: Path) -> None:
    full = read_av2_scenario(av2_scenario_dir)
    near = read_av2_scenario(av2_scenario_dir, lane_margin=0.0)
    assert 0 < len(near.lanes) < len(full.lanes)
    xy = full.positions[full.valid]
    lo, hi = xy.min(0), xy.max(0)
    expected = [lane for lane, c in zip(full.lanes.lane_ids.tolist(), full.lanes.centerlines)
                if (c.min(0) - 1.9 <= hi).all() and (c.max(0) + 1.9 >= lo).all()]
    assert near.lanes.lane_ids.tolist() == expected


def test_extra_log_maps_load(av2_extra_maps: list[Path]) -> None:
    assert len(av2_extra_maps) == 4
    for path in av2_extra_maps:
        lanes = read_av2_map_json(path)
        assert 150 <= len(lanes) <= 211, (path.name, len(lanes))
        assert all(c.shape == (10, 2) and np.isfinite(c).all() for c in lanes.centerlines)
        assert len(set(lanes.lane_ids.tolist())) == len(lanes)


def test_turn_direction_from_heading_change() -> None:
    angles = np.linspace(0.0, np.pi / 2, 10)
    quarter_left = np.stack([np.sin(angles), 1.0 - np.cos(angles)], axis=1) * 10  # heading east -> north
    # chords of a 9-segment quarter arc head 5 deg .. 85 deg: first-to-last change is 80 deg
    assert heading_change_deg(quarter_left) == pytest.approx(80.0, abs=1e-6)
    assert turn_direction_code(quarter_left) == 1
    assert turn_direction_code(quarter_left * [1.0, -1.0]) == 2  # mirrored: east -> south
    assert turn_direction_code(np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])) == 0
    bend = np.array([[0.0, 0.0], [10.0, 0.0], [10.0 + 10 * np.cos(0.35), 10 * np.sin(0.35)]])  # ~20 deg
    assert turn_direction_code(bend) == 0
    # heading wraps through +-180 deg (west-going lane bending to the south-west is a left turn)
    west_left = np.array([[0.0, 0.0], [-10.0, 0.0], [-20.0, -10.0]])
    assert heading_change_deg(west_left) == pytest.approx(45.0) and turn_direction_code(west_left) == 1
    assert heading_change_deg(np.array([[1.0, 1.0], [1.0, 1.0]])) == 0.0


def test_resample_polyline_and_midline() -> None:
    left = np.array([[0.0, 2.0], [9.0, 2.0]])
    right = np.array([[0.0, 0.0], [3.0, 0.0], [9.0, 0.0]])
    mid = 0.5 * (resample_polyline(left, 10) + resample_polyline(right, 10))
    assert np.allclose(mid, np.stack([np.arange(10.0), np.ones(10)], axis=1))
    corner = resample_polyline(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]), 3)
    assert np.allclose(corner, [[0, 0], [2, 0], [2, 2]])
