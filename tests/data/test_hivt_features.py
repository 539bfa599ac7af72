"""HiVT features on hand-built scenes: frame, masks, targets, lanes, lane-actor pairs, collate, CV baseline."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from support.sample_data import SAMPLE_CSVS

from fltp_flower.data.errors import DataError
from fltp_flower.data.hivt_features import (
    collate_hivt,
    constant_velocity_prediction,
    hivt_sample,
    lane_bboxes,
)
from fltp_flower.data.scene import LaneMap, Scene

T = 50


def make_lanes(centerlines: list[list[tuple[float, float]]], turn: list[int] | None = None) -> LaneMap:
    n = len(centerlines)
    return LaneMap(
        lane_ids=np.arange(100, 100 + n, dtype=np.int64),
        centerlines=tuple(np.asarray(c, dtype=np.float64) for c in centerlines),
        is_intersection=np.arange(n) % 2 == 1,
        turn_direction=np.asarray(turn if turn is not None else [0] * n, dtype=np.int8),
        has_traffic_control=np.arange(n) % 3 == 0,
        left_neighbor=np.full(n, -1, np.int64), right_neighbor=np.full(n, -1, np.int64),
        predecessors=((),) * n, successors=((),) * n,
    )


def make_scene(tracks: list[np.ndarray], valid: list[np.ndarray] | None = None, av: int = 0, agent: int = 1,
               lanes: LaneMap | None = None, seq_id: str = "s") -> Scene:
    """tracks: (T,2) city xy per agent; valid: (T,) bool per agent (all True by default)."""
    pos = np.stack(tracks).astype(np.float64)
    val = np.stack(valid) if valid is not None else np.ones(pos.shape[:2], bool)
    pos = np.where(val[..., None], pos, 0.0)
    types = np.array(["OTHERS"] * len(tracks), dtype=object)
    types[av], types[agent] = "AV", "AGENT"
    return Scene(seq_id=seq_id, city="PIT", timestamps=np.arange(T) * 0.1,
                 track_ids=np.array([f"t{i}" for i in range(len(tracks))]), object_types=types,
                 positions=pos, valid=val, agent_index=agent, av_index=av,
                 lanes=lanes if lanes is not None else LaneMap.empty(), source=f"{seq_id}.csv")


def line(start: tuple[float, float], step: tuple[float, float]) -> np.ndarray:
    return np.asarray(start) + np.arange(T)[:, None] * np.asarray(step)


def test_scene_frame_puts_av_at_origin_heading_x() -> None:
    theta = np.deg2rad(30.0)
    av = line((100.0, 200.0), (np.cos(theta), np.sin(theta)))
    agent = line((90.0, 210.0), (0.0, 1.0))  # moving +y in the city
    s = hivt_sample(make_scene([av, agent]))
    np.testing.assert_allclose(s["origin"], av[19], rtol=1e-6)
    assert s["theta"] == pytest.approx(theta, abs=1e-6)
    np.testing.assert_allclose(s["positions"][0, 19], [0.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(s["positions"][0, 18], [-1.0, 0.0], atol=1e-4)  # came from -x
    np.testing.assert_allclose(s["x"][0, 5], [1.0, 0.0], atol=1e-5)
    # city +y seen from a frame rotated by 30 deg: direction (sin 30, cos 30)
    np.testing.assert_allclose(s["x"][1, 5], [np.sin(theta), np.cos(theta)], atol=1e-5)
    assert s["rotate_angles"][0] == pytest.approx(0.0, abs=1e-6)
    assert s["rotate_angles"][1] == pytest.approx(np.pi / 2 - theta, abs=1e-5)


def test_gap_masks_displacements_and_dropped_tracks() -> None:
    av, agent = line((0, 0), (1, 0)), line((0, 5), (1, 0))
    gap = np.ones(T, bool)
    gap[5:8] = False  # missing at steps 5, 6, 7
    future_only = np.zeros(T, bool)
    future_only[30:] = True
    other = line((3, -4), (0.5, 0.5))
    s = hivt_sample(make_scene([line((9, 9), (1, 1)), av, agent, other],
                               [future_only, np.ones(T, bool), np.ones(T, bool), gap], av=1, agent=2))
    assert s["num_nodes"] == 3 and (s["av_index"], s["agent_index"]) == (0, 1)  # future-only track dropped
    np.testing.assert_array_equal(s["padding_mask"][2], ~gap)
    assert np.flatnonzero(s["bos_mask"][2]).tolist() == [0, 8]
    assert np.flatnonzero(s["bos_mask"][0]).tolist() == [0]
    zero_steps = np.flatnonzero(np.all(s["x"][2] == 0, axis=1)).tolist()
    assert zero_steps == [0, 5, 6, 7, 8]
    np.testing.assert_allclose(s["x"][2, 9], [0.5, 0.5], atol=1e-6)
    assert np.all(s["positions"][2, 5:8] == 0)


def test_future_fully_masked_rules_and_y_relative_to_step_19() -> None:
    av = line((0, 0), (1, 0))  # theta = 0, origin (19, 0)
    steady = line((10, 5), (2, 0))
    unseen_at_19 = np.ones(T, bool)
    unseen_at_19[16:20] = False
    single = np.zeros(T, bool)
    single[19:] = True  # one historical step only
    s = hivt_sample(make_scene([av, steady, line((0, -8), (1, 0)), line((5, 5), (0, 1))],
                               [np.ones(T, bool), np.ones(T, bool), unseen_at_19, single]))
    np.testing.assert_allclose(s["y"][1], np.stack([2.0 * np.arange(1, 31), np.zeros(30)], 1), atol=1e-5)
    for i in (2, 3):
        assert s["padding_mask"][i, 20:].all()
        assert np.all(s["y"][i] == 0)
    assert not s["padding_mask"][1, 20:].any()
    assert s["rotate_angles"][3] == 0.0
    # positions keep the observed future even where the targets are masked (as the official)
    np.testing.assert_allclose(s["positions"][2, 30], [30 - 19, -8], atol=1e-5)


def test_missing_av_history_is_a_data_error() -> None:
    v = np.ones(T, bool)
    v[18] = False
    with pytest.raises(DataError, match="step 18 or 19"):
        hivt_sample(make_scene([line((0, 0), (1, 0)), line((0, 3), (1, 0))], [v, np.ones(T, bool)]))


def test_lanes_in_manhattan_box_and_lane_actor_pairs_within_radius() -> None:
    # AV at (19, 0) @ step 19 heading +x -> scene frame = city frame shifted by (-19, 0)
    av = line((0, 0), (1, 0))
    lanes = make_lanes([
        [(29, 10), (39, 10), (49, 10)],        # 0 near: starts at scene (10,10), (20,10)
        [(80, 0), (90, 0)],                     # 1 horizontal, xmin 80 > 19 + 50: out
        [(70.5, -5), (70.5, 20)],               # 2 vertical at x = 70.5: box xmin 68.6 <= 69 -> in (halluc margin)
        [(59, 40), (64, 45)],                   # 3 in the box but start 56.6 m away -> in, no pair
        [(19, -69.5), (29, -69.5)],             # 4 horizontal at y=-69.5: box ymax -67.6 > -50 -> out... see below
    ], turn=[1, 2, 0, 1, 2])
    s = hivt_sample(make_scene([av, line((-40, 0), (1, 0))], lanes=lanes))
    # lane 4: normal is vertical, margin 1.9 -> ymax = -67.6 < -50 -> out. Agent 1 at (-21, 0): x-box [-71, 29].
    np.testing.assert_allclose(s["lane_positions"], [[10, 10], [20, 10], [51.5, -5], [40, 40]], atol=1e-5)
    np.testing.assert_allclose(s["lane_vectors"], [[10, 0], [10, 0], [0, 25], [5, 5]], atol=1e-5)
    assert s["turn_directions"].tolist() == [1, 1, 0, 1]
    assert s["is_intersections"].tolist() == [0, 0, 0, 1]
    assert s["traffic_controls"].tolist() == [1, 1, 0, 1]
    assert s["turn_directions"].dtype == np.uint8
    # agents at step 19 (scene frame): AV (0,0), agent (-40,0). Distances < 50:
    # lane vec 0 (10,10): AV 14.1 yes, agent 50.99 no; vec 1 (20,10): AV yes, agent 60.8 no;
    # vec 2 (51.5,-5): AV 51.7 no; vec 3 (40,40): AV 56.6 no.
    assert s["lane_actor_index"].T.tolist() == [[0, 0], [1, 0]]
    np.testing.assert_allclose(s["lane_actor_vectors"], [[10, 10], [20, 10]], atol=1e-5)


def test_lane_bbox_uses_hallucinated_width() -> None:
    box = lane_bboxes((np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[0.0, 0.0], [3.0, 4.0]])))
    np.testing.assert_allclose(box[0], [0, -1.9, 10, 1.9])
    np.testing.assert_allclose(box[1], [-1.9 * 0.8, -1.9 * 0.6, 3 + 1.9 * 0.8, 4 + 1.9 * 0.6])


def _reference_lane_actor(s: dict) -> set[tuple[int, int]]:
    at19 = np.flatnonzero(~s["padding_mask"][:, 19])
    return {(li, int(a)) for li, lp in enumerate(s["lane_positions"]) for a in at19
            if np.hypot(*(lp.astype(np.float64) - s["positions"][a, 19])) < 50.0}


def _random_scene(rng: np.random.Generator, seq: str) -> Scene:
    n = int(rng.integers(2, 7))
    tracks = [line(tuple(rng.uniform(-60, 60, 2)), tuple(rng.uniform(-2, 2, 2))) for _ in range(n)]
    valid = [np.ones(T, bool), np.ones(T, bool)] + [rng.random(T) < 0.7 for _ in range(n - 2)]
    lanes = make_lanes([np.cumsum(rng.uniform(-8, 8, (int(rng.integers(2, 6)), 2)), 0) + rng.uniform(-90, 90, 2)
                        for _ in range(int(rng.integers(3, 9)))])
    return make_scene(tracks, valid, lanes=lanes, seq_id=seq)


def test_collate_offsets_on_three_scene_batch() -> None:
    rng = np.random.default_rng(7)
    samples = [hivt_sample(_random_scene(rng, f"s{k}")) for k in range(3)]
    b = collate_hivt(samples)
    n = [s["num_nodes"] for s in samples]
    lane_n = [len(s["lane_vectors"]) for s in samples]
    a_off, l_off = np.cumsum([0] + n), np.cumsum([0] + lane_n)
    assert b["num_nodes"] == sum(n) and b["num_graphs"] == 3 and b["seq_id"] == ["s0", "s1", "s2"]
    assert b["batch"].tolist() == [k for k in range(3) for _ in range(n[k])]
    expected_edges = {(i + a_off[k], j + a_off[k]) for k in range(3) for i, j in itertools.permutations(range(n[k]), 2)}
    edges = list(map(tuple, b["edge_index"].T.tolist()))
    assert len(edges) == sum(k * (k - 1) for k in n) and set(edges) == expected_edges
    assert b["av_index"].tolist() == [a_off[k] + samples[k]["av_index"] for k in range(3)]
    assert b["agent_index"].tolist() == [a_off[k] + samples[k]["agent_index"] for k in range(3)]
    lane_scene = np.searchsorted(l_off, b["lane_actor_index"][0].numpy(), side="right") - 1
    assert np.array_equal(lane_scene, b["batch"][b["lane_actor_index"][1]].numpy())
    lane_pos = torch.from_numpy(np.concatenate([s["lane_positions"] for s in samples]))
    rebuilt = lane_pos[b["lane_actor_index"][0]] - b["positions"][b["lane_actor_index"][1], 19]
    torch.testing.assert_close(rebuilt, b["lane_actor_vectors"], atol=1e-4, rtol=0)
    for k, s in enumerate(samples):
        assert _reference_lane_actor(s) == set(map(tuple, s["lane_actor_index"].T.tolist()))
    assert b["edge_index"].dtype == torch.int64 and b["lane_actor_index"].dtype == torch.int64
    assert b["is_intersections"].dtype == torch.uint8 and b["padding_mask"].dtype == torch.bool
    assert b["x"].shape == (sum(n), 20, 2) and b["origin"].shape == (3, 2) and b["theta"].shape == (3,)


def test_constant_velocity_baseline_is_exact_on_constant_velocity_tracks() -> None:
    av = line((0, 0), (1, 0.5))
    agent = line((5, 5), (-0.8, 1.3))
    late = np.zeros(T, bool)
    late[10:] = True
    late[15] = False  # a gap does not matter: velocity from steps 18 -> 19
    b = collate_hivt([hivt_sample(make_scene([av, agent, line((-3, 2), (0.3, -0.7))],
                                             [np.ones(T, bool), np.ones(T, bool), late]))])
    pred = constant_velocity_prediction(b)
    c, s = torch.cos(b["rotate_angles"]), torch.sin(b["rotate_angles"])
    rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
    y_agent = torch.bmm(b["y"], rot)
    torch.testing.assert_close(pred, y_agent, atol=1e-4, rtol=1e-5)
    speed = torch.tensor([np.hypot(1, 0.5), np.hypot(0.8, 1.3), np.hypot(0.3, 0.7)], dtype=torch.float32)
    torch.testing.assert_close(pred[:, :, 0], speed[:, None] * torch.arange(1, 31), atol=1e-4, rtol=1e-5)
    assert torch.all(pred[:, :, 1].abs() < 1e-4)


def _reference_agent_fields(scene: Scene) -> dict[str, np.ndarray]:
    """The official per-actor loop, written plainly (scene frame, masks, x, y, rotate_angles)."""
    keep = [i for i in range(scene.num_agents) if scene.valid[i, :20].any()]
    av = keep.index(scene.av_index)
    origin = scene.positions[scene.av_index, 19]
    d = origin - scene.positions[scene.av_index, 18]
    th = np.arctan2(d[1], d[0])
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    n = len(keep)
    xs, pad = np.zeros((n, T, 2)), np.ones((n, T), bool)
    angles = np.zeros(n)
    for k, i in enumerate(keep):
        steps = np.flatnonzero(scene.valid[i])
        pad[k, steps] = False
        xs[k, steps] = (scene.positions[i, steps] - origin) @ rot
        hist = [t for t in steps if t < 20]
        if pad[k, 19] or len(hist) < 2:
            pad[k, 20:] = True
        if len(hist) > 1:
            h = xs[k, hist[-1]] - xs[k, hist[-2]]
            angles[k] = np.arctan2(h[1], h[0])
    x = np.zeros((n, 20, 2))
    y = np.zeros((n, 30, 2))
    for k in range(n):
        for t in range(1, 20):
            if not pad[k, t] and not pad[k, t - 1]:
                x[k, t] = xs[k, t] - xs[k, t - 1]
        for t in range(30):
            if not pad[k, 19] and not pad[k, 20 + t]:
                y[k, t] = xs[k, 20 + t] - xs[k, 19]
    return {"x": x, "y": y, "padding_mask": pad, "rotate_angles": angles, "positions": xs, "av": av}


def test_agent_fields_match_the_official_loop_on_random_scenes() -> None:
    rng = np.random.default_rng(3)
    for k in range(20):
        scene = _random_scene(rng, f"r{k}")
        ref, s = _reference_agent_fields(scene), hivt_sample(scene)
        assert s["av_index"] == ref["av"]
        np.testing.assert_array_equal(s["padding_mask"], ref["padding_mask"])
        for key in ("x", "y", "rotate_angles", "positions"):
            np.testing.assert_allclose(s[key], ref[key], atol=1e-4, err_msg=key)




def test_make_loader_order_is_fixed_by_the_seed() -> None:
    from fltp_flower.data.dataset import make_loader

    rng = np.random.default_rng(0)
    samples = [hivt_sample(_random_scene(rng, f"q{k}")) for k in range(10)]

    def order(seed: int) -> list[str]:
        return [sid for b in make_loader(samples, batch_size=3, shuffle=True, seed=seed) for sid in b["seq_id"]]

    assert order(5) == order(5)
    assert sorted(order(5)) == sorted(s["seq_id"] for s in samples)
    assert order(5) != order(6)
    assert [sid for b in make_loader(samples, 4, shuffle=False) for sid in b["seq_id"]] == [f"q{k}" for k in range(10)]


@pytest.mark.skipif(not SAMPLE_CSVS.is_dir(), reason="shared/data/argoverse sample CSVs not present beside the repo")
def test_real_sample_csvs_frame_and_mask_invariants() -> None:
    from fltp_flower.data.dataset import read_scene

    files = sorted(SAMPLE_CSVS.glob("*.csv"))[:12]
    samples = [hivt_sample(read_scene(f)) for f in files]
    b = collate_hivt(samples)
    av = b["av_index"]
    torch.testing.assert_close(b["positions"][av, 19], torch.zeros(len(files), 2), atol=1e-3, rtol=0)
    assert torch.all(b["positions"][av, 18, 0] < 0) and torch.all(b["positions"][av, 18, 1].abs() < 1e-3)
    assert not b["padding_mask"][b["agent_index"]].any()  # the AGENT is complete in Argoverse v1
    masked = b["padding_mask"][:, 20:]
    assert torch.all(b["y"][masked] == 0)
    assert torch.all(masked[b["padding_mask"][:, 19]])
    assert torch.all(~b["padding_mask"][:, :20].all(1))  # every kept track is seen in the history
    assert [s["seq_id"] for s in samples] == [f.stem for f in files]
