"""The synthetic scenes' sensor model (`synthetic.sensor`, applied by `synthetic.windows`) and the body-overlap
test (`synthetic.bodies`): hand-made boxes and discs, tracker noise / dropouts / id switches / timestamps on
generated scenes, the `noise=False` twin of a scene, and the v1 reader on irregular timestamps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.signal import savgol_filter

from fltp_flower.data.argoverse_v1 import read_sequence_csv, write_sequence_csv
from fltp_flower.data.scene import NUM_STEPS, Scene
from fltp_flower.data.synthetic import CITY_STYLES, city_network, generate_scenes
from fltp_flower.data.synthetic.bodies import overlapping_pairs
from fltp_flower.data.synthetic.generate import city_vector_map
from fltp_flower.data.synthetic.sensor import SWITCH_STRIDE, TIME_JITTER_MAX, occluded
from fltp_flower.data.synthetic.traffic import DT, SimConfig, SimRecord, simulate
from fltp_flower.data.synthetic.windows import EPOCH, SceneCutter

HALF_DIAG = float(np.hypot(2.25, 0.95))


# ---------------------------------------------------------------------------------------- helpers
def jitter(track: np.ndarray, valid: np.ndarray, window: int = 11) -> float:
    """Per-axis RMS residual of a track after savgol_filter(window, 3) on each valid run of >= `window`
    steps (NaN when there is none)."""
    edges = np.diff(np.concatenate([[0], valid.astype(np.int8), [0]]))
    res = [
        track[a:b] - savgol_filter(track[a:b], window, 3, axis=0)
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1))
        if b - a >= window
    ]
    return float(np.sqrt(np.mean(np.concatenate(res) ** 2))) if res else float("nan")


def body_and_k(track_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) simulation uid of each track's body and the index k of the track among that body's tracks."""
    number = np.array([int(t.rsplit("-", 1)[1]) for t in track_ids])
    return number % SWITCH_STRIDE, number // SWITCH_STRIDE


def pairs_of(positions, heading, is_vehicle, valid=None, margin=0.0) -> list[list[int]]:
    positions, heading = np.asarray(positions, float), np.asarray(heading, float)
    if positions.ndim == 2:  # one step
        positions, heading = positions[None], heading[None]
    valid = np.ones(heading.shape, bool) if valid is None else np.asarray(valid, bool)
    return overlapping_pairs(positions, heading, np.asarray(is_vehicle, bool), valid, margin).tolist()


# ------------------------------------------------------------------------------ bodies.py by hand
def test_head_on_boxes_touching_overlap_and_apart_do_not():
    assert pairs_of([[0, 0], [4.5, 0]], [0, np.pi], [True, True]) == [[0, 0, 1]]  # bumpers touch
    assert pairs_of([[0, 0], [4.6, 0]], [0, np.pi], [True, True]) == []  # 0.1 m apart
    assert pairs_of([[0, 0], [4.6, 0]], [0, np.pi], [True, True], margin=0.2) == [[0, 0, 1]]


def test_side_by_side_on_neighbouring_lanes_do_not_overlap():
    assert pairs_of([[0, 0], [0, 3.5]], [0, 0], [True, True]) == []
    assert pairs_of([[0, 0], [1.0, 1.85]], [0, 0], [True, True]) == [[0, 0, 1]]  # sides overlap by 5 cm


def test_t_bone_crossing_overlaps():
    # B (heading north) pokes 0.95 - (2.0 - 2.25) = 1.2 m into A's side
    assert pairs_of([[0, 0], [0, 2.0]], [0, np.pi / 2], [True, True]) == [[0, 0, 1]]
    assert pairs_of([[0, 0], [0, 3.3]], [0, np.pi / 2], [True, True]) == []  # 0.1 m off A's side


def test_rotated_45_degree_boxes_by_hand():
    # A along x at the origin, B rotated 45 degrees at (x, 0). B's extent along x is
    # (2.25 + 0.95) cos 45 = 2.2627 and its left corner (local (-2.25, -0.95)) lies at y = -0.919, inside A's
    # width: they touch at x = 2.25 + 2.2627 = 4.5127; B's width axis separates only beyond x = 4.543.
    assert pairs_of([[0, 0], [4.50, 0]], [0, np.pi / 4], [True, True]) == [[0, 0, 1]]
    assert pairs_of([[0, 0], [4.53, 0]], [0, np.pi / 4], [True, True]) == []
    # both rotated 45 degrees, side by side along their common width axis: 1.9 m apart touches, 2.0 not
    w = np.array([-np.sin(np.pi / 4), np.cos(np.pi / 4)])
    assert pairs_of([[0, 0], 1.9 * w], [np.pi / 4, np.pi / 4], [True, True]) == [[0, 0, 1]]
    assert pairs_of([[0, 0], 2.0 * w], [np.pi / 4, np.pi / 4], [True, True]) == []


def test_pedestrian_discs_against_boxes_and_each_other():
    assert pairs_of([[0, 0], [1.0, 0.2]], [0, 0], [True, False]) == [[0, 0, 1]]  # inside the box
    assert pairs_of([[0, 0], [0.5, 0.95 + 0.29]], [0, 0], [True, False]) == [[0, 0, 1]]  # 1 cm into it
    assert pairs_of([[0, 0], [0.5, 0.95 + 0.31]], [0, 0], [True, False]) == []
    corner = np.array([2.25, 0.95]) + 0.3 / np.sqrt(2) * np.array([1.0, 1.0])  # disc touching the corner
    assert pairs_of([corner * 1.01, [0, 0]], [0, 0], [False, True]) == []  # disc listed first
    assert pairs_of([corner * 0.99, [0, 0]], [0, 0], [False, True]) == [[0, 0, 1]]
    assert pairs_of([[0, 0], [0.59, 0]], [0, 0], [False, False]) == [[0, 0, 1]]
    assert pairs_of([[0, 0], [0.61, 0]], [0, 0], [False, False]) == []


def test_steps_validity_and_order_of_pairs():
    # three bodies over three steps; 1 and 2 overlap at steps 0 and 2, 0 and 1 at step 1 (where 2 is absent)
    pos = np.array(
        [
            [[0, 0], [20, 0], [21, 0]],
            [[0, 0], [1, 0], [21, 0]],
            [[0, 0], [20, 0], [20.5, 0.5]],
        ],
        float,
    )
    valid = np.array([[1, 1, 1], [1, 1, 0], [0, 1, 1]], bool)
    got = pairs_of(pos, np.zeros((3, 3)), [True, True, True], valid)
    assert got == [[0, 1, 2], [1, 0, 1], [2, 1, 2]]
    assert pairs_of(pos, np.zeros((3, 3)), [True, True, True], np.zeros((3, 3), bool)) == []


def _corners(c: np.ndarray, h: float) -> np.ndarray:
    u, v = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
    return np.array([c + a * 2.25 * u + b * 0.95 * v for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))])


def _polygons_overlap(p: np.ndarray, q: np.ndarray) -> bool:
    """Convex polygons overlap: an edge of one crosses an edge of the other, or a vertex lies inside."""

    def inside(point, poly):
        edges = np.roll(poly, -1, axis=0) - poly
        rel = point - poly
        return bool(np.all(edges[:, 0] * rel[:, 1] - edges[:, 1] * rel[:, 0] >= 0))

    def cross(a, b, c, d):
        def orient(p1, p2, p3):
            return np.sign((p2[0] - p1[0]) * (p3[1] - p1[1]) - (p2[1] - p1[1]) * (p3[0] - p1[0]))

        return orient(a, b, c) != orient(a, b, d) and orient(c, d, a) != orient(c, d, b)

    if any(inside(x, q) for x in p) or any(inside(x, p) for x in q):
        return True
    return any(cross(p[i], p[(i + 1) % 4], q[j], q[(j + 1) % 4]) for i in range(4) for j in range(4))


def test_random_boxes_agree_with_a_polygon_intersection_test():
    rng = np.random.default_rng(0)
    n = 400
    pos = rng.uniform(-4, 4, (n, 2, 2))
    head = rng.uniform(-np.pi, np.pi, (n, 2))
    got = {(t, i, j) for t, i, j in overlapping_pairs(pos, head, np.ones(2, bool), np.ones((n, 2), bool))}
    want = {
        (t, 0, 1)
        for t in range(n)
        if _polygons_overlap(_corners(pos[t, 0], head[t, 0]), _corners(pos[t, 1], head[t, 1]))
    }
    assert 50 < len(want) < n - 50 and got == want
    far = np.linalg.norm(pos[:, 0] - pos[:, 1], axis=1) > 2 * HALF_DIAG
    assert not any(far[t] for t, _, _ in got)


def test_occlusion_by_a_box_between_sensor_and_target():
    # sensor at the origin; a car across the line of sight at x = 10 hides targets behind it on that bearing
    rel = np.array([[[10.0, 0.0], [30.0, 0.0], [30.0, 8.0], [5.0, 0.0], [-30.0, 0.0]]])
    heading = np.array([[np.pi / 2, 0, 0, 0, 0]])  # the occluder stands across the ray (2.25 m half-length)
    present = np.ones((1, 5), bool)
    got = occluded(rel, heading, present, np.array([True, False, False, False, False]), np.arange(1, 5))
    # the box's corners span bearings up to atan(2.25 / 9.05) = 13.96 deg each side: (30, 0) is behind it,
    # (30, 8) at 14.93 deg beside it, (5, 0) nearer than it, (-30, 0) behind the sensor
    assert got.tolist() == [[True, False, False, False]]
    present[0, 0] = False
    assert not occluded(
        rel, heading, present, np.array([True, False, False, False, False]), np.arange(1, 5)
    ).any()


# ------------------------------------------------------------------------------- generated scenes
@pytest.fixture(scope="module")
def scenes() -> dict[str, list[Scene]]:
    return {city: generate_scenes(city, 60, seed=0) for city in ("URBAN", "SUBURB")}


def test_av_and_agent_valid_throughout_with_their_own_ids(scenes):
    for scene in scenes["URBAN"] + scenes["SUBURB"]:
        assert (
            scene.object_types[:2].tolist() == ["AV", "AGENT"] and (scene.object_types[2:] == "OTHERS").all()
        )
        assert scene.valid[[scene.av_index, scene.agent_index]].all()
        assert scene.track_ids[scene.av_index] == "00000000-0000-0000-0000-000000000000"
        _, k = body_and_k(scene.track_ids)
        assert k[scene.agent_index] == 0  # the focal body's first (and only) id


def test_track_ids_are_unique_and_switched_ids_continue_one_body(scenes):
    switched = 0
    for scene in scenes["URBAN"] + scenes["SUBURB"]:
        assert len(set(scene.track_ids.tolist())) == scene.num_agents
        body, k = body_and_k(scene.track_ids)
        for b in np.unique(body[k > 0]):
            rows = np.flatnonzero(body == b)
            rows = rows[np.argsort(k[rows])]
            assert k[rows].tolist() == list(range(len(rows)))  # ids uid, uid + S, uid + 2 S, ...
            first = scene.valid[rows].argmax(1)
            last = NUM_STEPS - 1 - scene.valid[rows, ::-1].argmax(1)
            assert (first[1:] > last[:-1]).all()  # one after another, never two at once
            switched += len(rows) - 1
        assert scene.valid.any(1).all()
        both = scene.valid[:, 1:] & scene.valid[:, :-1]
        step = np.linalg.norm(np.diff(scene.positions, axis=1), axis=2)[both]
        # no teleports: below 10 m even where a fast track catches up after coasting 3 steps (real: ~7 m)
        assert step.max(initial=0.0) < 10.0
    assert switched > 20


def test_tracker_noise_jitter_matches_the_real_sample(scenes):
    """Per-axis savgol(11, 3) residual RMS, median over tracks; the 46 real v1.1 CSVs give 0.11 (AGENT),
    0.11 (OTHERS), 0.017 (AV) with this measure."""
    every = scenes["URBAN"] + scenes["SUBURB"]
    focal = [jitter(s.positions[s.agent_index], s.valid[s.agent_index]) for s in every]
    av = [jitter(s.positions[s.av_index], s.valid[s.av_index]) for s in every]
    others = [jitter(s.positions[i], s.valid[i]) for s in every for i in range(2, s.num_agents)]
    others = np.array(others)[np.isfinite(others)]
    assert 0.07 < np.median(focal) < 0.16
    assert 0.08 < np.median(others) < 0.16
    assert np.median(av) < 0.04
    assert np.percentile(others, 90) > 2 * np.median(others)  # heavy tail across tracks


def test_fragments_range_and_stationary_focal_share(scenes):
    every = scenes["URBAN"] + scenes["SUBURB"]
    others = np.concatenate([s.valid[2:].sum(1) for s in every])
    fragments = others[others < NUM_STEPS]
    assert 0.6 < fragments.shape[0] / others.shape[0] < 0.95
    assert 6 <= np.median(fragments) <= 20
    far = [np.linalg.norm(s.positions[2:] - s.positions[:1], axis=-1)[s.valid[2:]].max() for s in every]
    assert 85.0 < np.median(far) < 110.0  # sensor range 100 m (+ 30 m around the focal agent)
    speed = [
        np.linalg.norm(np.diff(savgol_filter(s.focal_track, 11, 3, axis=0), axis=0), axis=1).sum() / 4.9
        for s in every
    ]
    assert np.mean(np.array(speed) < 1.0) <= 0.06


def test_timestamps_jitter_a_few_ms_and_stay_increasing(scenes):
    spreads = []
    for scene in scenes["URBAN"] + scenes["SUBURB"]:
        stamps = scene.timestamps
        assert stamps.shape == (NUM_STEPS,) and np.all(np.diff(stamps) > 0)
        np.testing.assert_allclose(stamps, np.round(stamps, 3), rtol=0, atol=1e-6)  # whole ms
        grid = stamps[0] + np.arange(NUM_STEPS) * DT
        off = stamps - grid - np.median(stamps - grid)
        assert np.abs(off).max() <= 2 * TIME_JITTER_MAX + 0.002
        spreads.append(np.diff(stamps).std())
    assert 0.002 < np.median(spreads) < 0.008  # the real v1.1 sample: ~5 ms


# ----------------------------------------------------------------------- noise=False and overlaps
@pytest.fixture(scope="module")
def twin() -> tuple[SimRecord, list[Scene], list[Scene]]:
    """One SUBURB simulation cut twice from equal generators: with noise and without."""
    city = "SUBURB"
    net, style = city_network(city), CITY_STYLES[city]
    cfg = SimConfig(warmup_s=8.0, record_s=12.0, max_vehicles=400, density=15.0, inflow=0.15)
    record = simulate(net, style, cfg, np.random.default_rng(7))
    out = []
    for noise in (True, False):
        cutter = SceneCutter(
            net, city_vector_map(city), record, record.num_vehicles, np.random.default_rng(11),
            time_offset=0.0, with_lanes=False, noise=noise,
        )  # fmt: skip
        out.append(cutter.cut(12, style.window_mix, set(), list(range(1, 13))))
    return record, out[0], out[1]


def _ground_truth(record: SimRecord, scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(N, T, 2) positions and (N, T) headings from the record for every track of a noise-free scene, the
    tracks' (N,) is_vehicle, and the window's first record step."""
    start = round((scene.timestamps[0] - EPOCH - record.start_time) / DT)
    body, _ = body_and_k(scene.track_ids)
    av_slot = int(np.argmin(np.linalg.norm(record.positions[start] - scene.positions[0, 0], axis=1)))
    body[0] = record.uid[start, av_slot]
    window = record.uid[start : start + NUM_STEPS]
    slots = np.array([np.flatnonzero((window == b).any(0))[0] for b in body])
    steps = start + np.arange(NUM_STEPS)
    return (
        record.positions[steps[None], slots[:, None]],
        record.heading[steps[None], slots[:, None]],
        np.asarray(record.is_vehicle)[slots],
        start,
    )


def test_noise_off_gives_ground_truth_with_the_same_tracks(twin):
    record, noisy, clean = twin
    assert len(noisy) == len(clean) == 12
    scales = []
    for a, b in zip(noisy, clean):
        assert a.track_ids.tolist() == b.track_ids.tolist()
        assert a.object_types.tolist() == b.object_types.tolist()
        np.testing.assert_array_equal(a.valid, b.valid)
        truth, _, _, _ = _ground_truth(record, b)
        np.testing.assert_allclose(b.positions[b.valid], truth[b.valid], rtol=0, atol=1e-4)
        np.testing.assert_allclose(np.diff(b.timestamps), DT, atol=1e-6)  # on the 10 Hz grid
        assert not np.allclose(np.diff(a.timestamps), DT, atol=1e-4)
        # noisy minus clean: the tracker noise (plus a few cm from the sampling-time shift)
        diff = np.where(a.valid[..., None], a.positions - b.positions, np.nan)
        scales += np.sqrt(np.nanmean(diff[2:] ** 2, axis=(1, 2))).tolist()
        assert np.sqrt(np.nanmean(diff[0] ** 2)) < 0.1  # the AV: localisation only
    assert 0.08 < np.median(scales) < 0.2  # per-axis noise scale of AGENT and OTHERS tracks


def test_noise_free_scenes_hold_no_overlapping_bodies(twin):
    record, _, clean = twin
    for scene in clean:
        _, heading, vehicle, _ = _ground_truth(record, scene)
        pairs = overlapping_pairs(scene.positions.transpose(1, 0, 2), heading.T, vehicle, scene.valid.T)
        assert not (vehicle[pairs[:, 1]] | vehicle[pairs[:, 2]]).any(), scene.seq_id


def _record(overlap_at: range | None) -> SimRecord:
    """Three vehicles driving east at 10 m/s on lane 0 (focal, AV 20 m behind, another 40 m ahead) and two
    pedestrians standing on one spot; with `overlap_at` the third vehicle sits on the AV at those steps."""
    steps = 60
    t = np.arange(steps) * DT
    pos = np.zeros((steps, 5, 2))
    pos[:, 0, 0] = 10.0 * t
    pos[:, 1, 0] = 10.0 * t - 20.0
    pos[:, 2, 0] = 10.0 * t + 40.0
    if overlap_at is not None:
        pos[overlap_at, 2] = pos[overlap_at, 1] + [1.0, 0.5]
    pos[:, 3] = pos[:, 4] = [0.0, 10.0]  # walkers overlapping each other: they may
    uid = np.tile(np.array([1, 2, 3, 10**9, 10**9 + 1]), (steps, 1))
    lane = np.zeros((steps, 5), np.int32)
    lane[:, 3:] = -1
    return SimRecord(
        positions=pos, uid=uid, lane=lane, heading=np.zeros((steps, 5)),
        is_vehicle=np.array([True, True, True, False, False]), start_time=0.0,
    )  # fmt: skip


def test_a_scene_whose_ground_truth_overlaps_is_rejected_and_counted():
    net = city_network("SUBURB")
    mix = (1.0, 1.0, 1.0, 1.0)
    fine = SceneCutter(
        net, city_vector_map("SUBURB"), _record(None), 3, np.random.default_rng(0), 0.0, with_lanes=False
    )
    got = fine.cut(1, mix, set(), [1])
    assert len(got) == 1 and fine.rejected_overlap == 0
    assert got[0].num_agents >= 3  # the walkers are in range too
    bad = SceneCutter(
        net,
        city_vector_map("SUBURB"),
        _record(range(30, 34)),
        3,
        np.random.default_rng(0),
        0.0,
        with_lanes=False,
    )
    assert bad.cut(1, mix, set(), [1]) == [] and bad.rejected_overlap > 0


# --------------------------------------------------------------------- v1 reader, irregular stamps
def test_irregular_timestamps_read_back_with_all_50_steps(scenes, tmp_path):
    scene = scenes["URBAN"][0]
    assert not np.allclose(np.diff(scene.timestamps), DT, atol=1e-4)
    path = tmp_path / "1.csv"
    write_sequence_csv(path, scene)
    back = read_sequence_csv(path)
    np.testing.assert_array_equal(back.timestamps, scene.timestamps)
    np.testing.assert_array_equal(back.valid, scene.valid)
    np.testing.assert_array_equal(back.positions, scene.positions)
    assert back.track_ids.tolist() == scene.track_ids.tolist()
    # stamps as the real logs have them (sub-ms digits, 0.09-0.11 s apart): the same
    rng = np.random.default_rng(0)
    real_like = 315971499.0250085 + np.cumsum(np.r_[0.0, rng.uniform(0.09, 0.11, NUM_STEPS - 1)])
    other = dataclasses.replace(scene, timestamps=real_like)
    write_sequence_csv(path, other)
    back = read_sequence_csv(path)
    assert back.timestamps.shape == (NUM_STEPS,)
    np.testing.assert_array_equal(back.timestamps, real_like)
    np.testing.assert_array_equal(back.positions, scene.positions)
