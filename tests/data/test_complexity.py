"""Scene complexity (SPEC §5) on hand-built scenes with hand-computed answers."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from support.sample_data import SAMPLE_CSVS

from fltp_flower.data import complexity as complexity_module
from fltp_flower.data.complexity import (
    COMPLEXITY_VERSION,
    METADATA_COLUMNS,
    METADATA_VERSION_KEY,
    NormConstants,
    StaleMetadataError,
    complexity,
    features_table,
    left_turns,
    metadata_version,
    normalise,
    rank_edges,
    ranks,
    read_metadata,
    sampled_headings,
    scene_features,
    score_corpus,
    strata,
    write_metadata,
)
from fltp_flower.data.errors import DataError
from fltp_flower.data.scene import NO_LANE, NUM_STEPS, LaneMap, Scene


def polyline(headings_deg: list[float], step: float = 1.0, start=(0.0, 0.0)) -> np.ndarray:
    """(len+1, 2) points walking `step` metres along each heading in turn."""
    rad = np.deg2rad(np.asarray(headings_deg, float))
    steps = step * np.stack([np.cos(rad), np.sin(rad)], axis=1)
    return np.concatenate([[start], start + np.cumsum(steps, axis=0)])


def lanes(centerlines: list[np.ndarray], intersection: list[bool]) -> LaneMap:
    n = len(centerlines)
    return LaneMap(
        lane_ids=np.arange(n, dtype=np.int64),
        centerlines=tuple(np.asarray(c, float) for c in centerlines),
        is_intersection=np.array(intersection, bool),
        turn_direction=np.zeros(n, np.int8),
        has_traffic_control=np.zeros(n, bool),
        left_neighbor=np.full(n, NO_LANE, np.int64),
        right_neighbor=np.full(n, NO_LANE, np.int64),
        predecessors=((),) * n,
        successors=((),) * n,
    )


def scene(
    focal: np.ndarray, extra_ids: tuple[str, ...] = ("av",), lane_map: LaneMap | None = None, seq="s"
) -> Scene:
    """A scene whose focal track is `focal` ((50, 2)); extra tracks stand at the origin."""
    assert focal.shape == (NUM_STEPS, 2)
    n = 1 + len(extra_ids)
    positions = np.zeros((n, NUM_STEPS, 2))
    positions[0] = focal
    return Scene(
        seq_id=seq,
        city="PIT",
        timestamps=np.arange(NUM_STEPS) * 0.1,
        track_ids=np.array(["focal", *extra_ids]),
        object_types=np.array(["AGENT"] + ["AV"] + ["OTHERS"] * (n - 2)),
        positions=positions,
        valid=np.ones((n, NUM_STEPS), bool),
        agent_index=0,
        av_index=1,
        lanes=lane_map if lane_map is not None else LaneMap.empty(),
        source=f"/x/{seq}.csv",
    )


def turns_of(headings: list[float], step: float = 1.5) -> int:
    """t of a track of 49 `step`-metre steps. With step > 1 m every step is a heading sample (the anchor is
    always the previous point), so θ_i = headings[i − 1] for i = 1..49 and θ_0 = headings[0]."""
    assert len(headings) == NUM_STEPS - 1
    return int(scene_features(scene(polyline(headings, step)))[0])


def unwrapped_deg(track: np.ndarray) -> np.ndarray:
    """(50,) unwrapped θ in degrees of one (50, 2) track."""
    theta, _ = sampled_headings(track[None])
    return np.rad2deg(np.unwrap(theta[0]))


def turning_indices(track: np.ndarray) -> list[int]:
    """The i in 0..39 with δ_i = θ_{i+10} − θ_i > 30°."""
    theta = unwrapped_deg(track)
    return np.flatnonzero(theta[10:] - theta[:-10] > 30.0).tolist()


def reference_left_turns(track: np.ndarray) -> int:
    """SPEC §5's revised rule written out literally, one scene at a time (the cross-check of `left_turns`)."""
    theta: list[float | None] = [None] * NUM_STEPS
    anchor, current = track[0], None
    for i in range(1, NUM_STEPS):
        offset = track[i] - anchor
        if math.hypot(offset[0], offset[1]) >= 1.0:
            current, anchor = math.atan2(offset[1], offset[0]), track[i]
        theta[i] = current
    first = next((i for i in range(1, NUM_STEPS) if theta[i] is not None), None)
    if first is None:
        return 0
    for i in range(first):
        theta[i] = theta[first]
    unwrapped = np.unwrap(np.array(theta, float))
    turning = [i for i in range(NUM_STEPS - 10) if unwrapped[i + 10] - unwrapped[i] > math.radians(30.0)]
    turns, last = 0, None
    for i in turning:
        if last is None or i - last > 10:
            turns += 1
        last = i
    return turns


# ---- t: left turns ----------------------------------------------------------------------------------------


def test_straight_track_has_no_left_turn() -> None:
    # θ_i = 37° for every i: every δ_i = 0
    assert turns_of([37.0] * 49) == 0
    assert turns_of([37.0] * 49, step=0.3) == 0  # samples every 4th step, all at 37° (up to rounding)


def test_l_shaped_left_turn_counts_once() -> None:
    # θ_i = 0° for i ≤ 25, 90° for i ≥ 26: δ_i = 90° for i = 16..25 (i < 26 ≤ i + 10), else 0: one turn
    track = polyline([0.0] * 25 + [90.0] * 24, step=1.5)
    assert turning_indices(track) == list(range(16, 26))
    assert turns_of([0.0] * 25 + [90.0] * 24) == 1


def test_left_arc_of_90_degrees_in_2_s_at_8_m_per_s_is_one_turn() -> None:
    # 15 steps east, a 20-step arc turning 4.5° per step (20 × 0.1 s = 2 s, 20 × 0.8 m = 16 m), 14 steps
    # north; 0.8 m per step (8 m/s). One step is < 1 m and two are ≥ 1 m (the arc's 2-step chord is
    # 1.6 cos 2.25° m), so samples fall on the even steps 2, 4, ..., 48 and θ is a non-decreasing staircase
    # 0° → 90°. Inside the arc a 10-step window spans 5 samples = 45°; δ_i is a moving sum of non-negative
    # increments shaped like a plateau, so the i with δ_i > 30° form one interval: one turn.
    headings = [0.0] * 15 + [4.5 * j for j in range(1, 21)] + [90.0] * 14
    track = polyline(headings, step=0.8)
    theta = unwrapped_deg(track)
    assert theta[0] == 0.0 and theta[-1] == pytest.approx(90.0) and (np.diff(theta) >= -1e-9).all()
    turning = turning_indices(track)
    assert turning == list(range(turning[0], turning[-1] + 1)) and len(turning) > 10
    assert turns_of(headings, step=0.8) == 1
    mirrored = polyline([-h for h in headings], step=0.8)  # the same arc to the right
    assert scene_features(scene(mirrored))[0] == 0


def test_right_turn_is_not_a_left_turn() -> None:
    # θ goes 0° → −90°: every δ_i ≤ 0
    assert turns_of([0.0] * 25 + [-90.0] * 24) == 0


def test_two_left_turns_separated_by_a_long_straight_count_twice() -> None:
    # headings: 3 × 0°, 9°, 18°, ..., 90° (10 steps), 22 × 90°, 99°, ..., 180° (10 steps), 4 × 180°.
    # θ_0..3 = 0, θ_i = 9(i − 3) for i = 4..13, θ_14..35 = 90, θ_i = 90 + 9(i − 35) for i = 36..45,
    # θ_46..49 = 180.
    # First turn: δ_i = 90 − 9(i − 3) for i = 4..9 (> 30 ⇔ i ≤ 9), δ_0..3 ≥ 63: i = 0..9.
    # Second turn: δ_i = 9(i − 25) for i = 26..35 (> 30 ⇔ i ≥ 29), δ_36..39 = 90 − 9(i − 35) ≥ 54: i = 29..39.
    # The gap 29 − 9 = 20 > 10: two turns.
    arc = [9.0 * j for j in range(1, 11)]
    headings = [0.0] * 3 + arc + [90.0] * 22 + [90.0 + h for h in arc] + [180.0] * 4
    track = polyline(headings, step=1.5)
    assert turning_indices(track) == list(range(10)) + list(range(29, 40))
    assert turns_of(headings) == 2


def test_two_close_left_turns_merge_into_one() -> None:
    # θ = 0° for i ≤ 20, 90° for 21..25, 180° for 26..49: δ_11..15 = 90, δ_16..20 = 180, δ_21..25 = 90:
    # one run
    assert turns_of([0.0] * 20 + [90.0] * 5 + [180.0] * 24) == 1


def test_turning_indices_10_apart_are_one_turn_and_11_apart_two() -> None:
    # θ_i = headings[i − 1] (1.5 m steps). Single-step spikes θ_13 = 40°, θ_23 = 80°, else 0:
    # δ_3 = θ_13 − θ_3 = 40, δ_13 = θ_23 − θ_13 = 40, δ_23 = θ_33 − θ_23 = −80, every other δ_i = 0
    # -> turning indices {3, 13}, 13 − 3 = 10 ≤ 10: the same turn.
    ten = [0.0] * 49
    ten[12], ten[22] = 40.0, 80.0
    assert turning_indices(polyline(ten, 1.5)) == [3, 13]
    assert turns_of(ten) == 1
    # θ_13 = 40°, θ_24 = 40°, else 0: δ_3 = 40, δ_14 = θ_24 − θ_14 = 40, δ_13 = −40, δ_24 = −40
    # -> turning indices {3, 14}, 14 − 3 = 11 > 10: two turns.
    eleven = [0.0] * 49
    eleven[12], eleven[23] = 40.0, 40.0
    assert turning_indices(polyline(eleven, 1.5)) == [3, 14]
    assert turns_of(eleven) == 2


def test_turn_threshold_is_30_degrees_per_second() -> None:
    # heading grows 2.5°/step: θ_0 = θ_1 = 0, θ_i = 2.5(i − 1), so δ_0 = 22.5 and δ_i = 25 (no turn);
    # 4°/step: δ_0 = 36, δ_i = 40 (one run); 2.9°/step: δ ≤ 29 (none); 3.1°/step: δ_i = 31 for i ≥ 1 (one)
    assert turns_of([2.5 * i for i in range(49)]) == 0
    assert turns_of([4.0 * i for i in range(49)]) == 1
    assert turns_of([2.9 * i for i in range(49)]) == 0
    assert turns_of([3.1 * i for i in range(49)]) == 1


def test_left_turn_through_plus_minus_180_is_unwrapped() -> None:
    # heading 150 -> 270 deg counter-clockwise crosses atan2's wrap at 180 deg; unwrapped θ rises steadily
    assert turns_of([150.0] * 15 + [150.0 + 6.0 * i for i in range(1, 21)] + [270.0] * 14) == 1


def test_sample_threshold_is_at_least_1_m() -> None:
    # p_1..p_49 = (0, 1.0): ‖p_1 − p_0‖ = 1.0 exactly is a sample (≥), θ = 90° throughout; 0.999 m is none
    track = np.zeros((NUM_STEPS, 2))
    track[1:, 1] = 1.0
    theta, sampled = sampled_headings(track[None])
    assert sampled[0] and np.allclose(np.rad2deg(theta[0]), 90.0)
    track[1:, 1] = 0.999
    theta, sampled = sampled_headings(track[None])
    assert not sampled[0] and (theta[0] == 0).all()
    assert left_turns(track[None])[0] == 0


def test_steps_before_the_first_sample_take_its_heading() -> None:
    # standing at the origin for p_0..p_20, then 1.5 m steps north: the first sample is at i = 21 (90°) and
    # θ_0..θ_20 are back-filled with 90°, so θ is 90° throughout and t = 0. Had θ_0..θ_20 stayed 0°,
    # δ_11..δ_20 would be 90°: one (spurious) turn.
    track = np.zeros((NUM_STEPS, 2))
    track[21:, 1] = 1.5 * np.arange(1, NUM_STEPS - 20)
    theta, sampled = sampled_headings(track[None])
    assert sampled[0] and np.allclose(np.rad2deg(theta[0]), 90.0)
    assert scene_features(scene(track))[0] == 0
    # the same with the first sample east (i = 21) and north after it: θ_0..21 = 0°, θ_22.. = 90°,
    # δ_12..21 = 90°: one turn, counted from the back-filled east heading
    track[21:] = [1.5, 0.0]
    track[22:, 1] = 1.5 * np.arange(1, NUM_STEPS - 21)
    assert turning_indices(track) == list(range(12, 22))
    assert scene_features(scene(track))[0] == 1


def test_standing_still_with_jitter_has_no_turns() -> None:
    # every position within 0.3 m of the origin: ‖p_i − p_0‖ ≤ 0.6 < 1 m, so there is no sample: t = 0
    rng = np.random.default_rng(7)
    angle, radius = rng.uniform(0, 2 * np.pi, NUM_STEPS), 0.3 * np.sqrt(rng.uniform(0, 1, NUM_STEPS))
    track = radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    assert not sampled_headings(track[None])[1][0]
    assert scene_features(scene(track))[0] == 0


def test_slow_drift_with_zigzag_jitter_has_no_turns() -> None:
    # p_i = (0.05 i, ±0.1): 0.5 m/s east with 0.2 m side-to-side jitter every step. A sample's offset has
    # |Δy| ≤ 0.2 m, ‖Δ‖ ≥ 1 m and Δx > 0, so its heading lies within asin(0.2) = 11.5° of east; any δ_i is
    # then ≤ 23.1° < 30°: t = 0.
    i = np.arange(NUM_STEPS)
    track = np.stack([0.05 * i, 0.1 * (-1.0) ** i], axis=1)
    theta, sampled = sampled_headings(track[None])
    assert sampled[0] and np.abs(np.rad2deg(theta[0])).max() < 11.6
    assert scene_features(scene(track))[0] == 0


def test_pause_holds_the_previous_heading() -> None:
    # 15 × 1.5 m east; a pause of 10 × 5 cm steps north then west (it ends 0.35 m from the anchor p_15, so no
    # sample: θ stays 0°); then east again: the first sample is 2 steps on, at atan(0.25 / 1.75) = 8.1°,
    # then 0°.
    # θ only moves 0° → 8.1° → 0°: no left turn.
    east = polyline([0.0] * 15, step=1.5)
    pause = polyline([90.0] * 5 + [180.0] * 5, step=0.05, start=east[-1])[1:]
    rest = polyline([0.0] * 24, start=pause[-1])[1:]
    track = np.concatenate([east, pause, rest])
    theta = unwrapped_deg(track)
    assert (theta[:27] == 0).all() and theta[27] == pytest.approx(np.rad2deg(np.arctan2(0.25, 1.75)))
    assert scene_features(scene(track))[0] == 0


def test_track_that_never_moves_has_no_turns_and_zero_speed() -> None:
    features = scene_features(scene(np.zeros((NUM_STEPS, 2))))
    assert features[0] == 0 and features[1] == 0.0


def test_vectorised_left_turns_match_the_literal_rule() -> None:
    # random drives: speeds 0.02..2.5 m/step, heading random walks, some jitter; each scene alone and batched
    rng = np.random.default_rng(11)
    tracks = []
    for _ in range(300):
        speed = rng.uniform(0.02, 2.5)
        heading = np.cumsum(rng.normal(0, rng.uniform(0.01, 0.4), NUM_STEPS - 1)) + rng.uniform(-np.pi, np.pi)
        steps = speed * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        track = np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])
        tracks.append(track + rng.normal(0, rng.choice([0.0, 0.05, 0.3]), track.shape))
    batch = np.stack(tracks)
    expected = np.array([reference_left_turns(t) for t in batch])
    got = left_turns(batch)
    assert got.dtype == np.int64 and got.shape == (300,)
    np.testing.assert_array_equal(got, expected)
    assert len(set(expected.tolist())) >= 3  # the sample exercises 0, 1 and more turns


def test_real_slow_noisy_track_44_is_not_a_turn_festival() -> None:
    path = SAMPLE_CSVS / "44.csv"
    if not path.exists():
        pytest.skip(f"real Argoverse sample CSV absent ({path})")
    from fltp_flower.data.argoverse_v1 import read_sequence_csv

    features = scene_features(read_sequence_csv(path))
    # 2.4 m/s with many near-zero steps (the old 0.1 m rule gave t = 10). Net-displacement samples fall at
    # steps 5, 10, 15, 22, 30, 37, 42, 47 with headings −42.4°, −54.2°, −60.7°, −35.5°, −62.7°, −47.2°,
    # −59.1°, −62.9°; θ is piecewise constant, so the largest counter-clockwise rise inside a 10-step window
    # is −60.7° → −35.5° = 25.2° (θ_15..21 to θ_22..29) < 30°: t = 0.
    assert features[1] == pytest.approx(2.39, abs=0.01)
    track = read_sequence_csv(path).positions[read_sequence_csv(path).agent_index]
    theta = unwrapped_deg(track)
    changes = np.flatnonzero(np.diff(theta)) + 1
    np.testing.assert_array_equal(changes, [10, 15, 22, 30, 37, 42, 47])  # (the first sample, 5, back-fills)
    np.testing.assert_allclose(
        theta[[5, 10, 15, 22, 30, 37, 42, 47]],
        [-42.4, -54.2, -60.7, -35.5, -62.7, -47.2, -59.1, -62.9],
        atol=0.05,
    )
    assert (theta[10:] - theta[:-10]).max() == pytest.approx(25.2, abs=0.05)
    assert features[0] == 0


# t per real v1.1 sample file: all others are 0 (measured with the rule above; data facts, not tuning)
REAL_SAMPLE_TURNS = {"16": 1, "26": 1, "38": 2}


def test_left_turn_distribution_over_the_real_sample_files() -> None:
    files = sorted(SAMPLE_CSVS.glob("*.csv"))
    if len(files) != 46:
        pytest.skip(f"the 46 real Argoverse sample CSVs are absent ({SAMPLE_CSVS})")
    from fltp_flower.data.argoverse_v1 import read_sequence_csv

    turns = left_turns(np.stack([(s := read_sequence_csv(f)).positions[s.agent_index] for f in files]))
    got = {f.stem: int(t) for f, t in zip(files, turns) if t}
    # 16.csv: a real left bend at 5.8 m/s (θ −93° → −39° over the last 15 steps), turning indices 33..39.
    # 26.csv: 11 m/s with tracker glitches (θ jumps to −241° then −98° near step 42-43): turning index 33.
    # 38.csv: 5.4 m/s with glitches at steps 34-37: turning indices {24, 25} and {36}, 11 apart: two turns.
    assert got == REAL_SAMPLE_TURNS
    assert np.bincount(turns).tolist() == [43, 2, 1]


# ---- v, d, λ ----------------------------------------------------------------------------------------------


def test_mean_speed_is_path_length_over_4_9_s() -> None:
    assert scene_features(scene(polyline([20.0] * 49, step=0.2)))[1] == pytest.approx(2.0)
    # L-shaped: 49 steps of 1 m -> 49 m / 4.9 s = 10 m/s
    assert scene_features(scene(polyline([0.0] * 25 + [90.0] * 24)))[1] == pytest.approx(10.0)


def test_intersection_distance_uses_only_intersection_lanes() -> None:
    track = polyline([0.0] * 49)  # x = 0..49 on y = 0
    near_plain = np.stack([np.arange(50.0), np.full(50, 1.0)], axis=1)
    far_intersection = np.stack([np.arange(50.0), np.full(50, 5.0)], axis=1)
    lane_map = lanes([near_plain, far_intersection], [False, True])
    assert scene_features(scene(track, lane_map=lane_map))[2] == pytest.approx(5.0)


def test_intersection_distance_is_capped_at_100_m() -> None:
    track = polyline([0.0] * 49, step=3.0)  # x = 0, 3, ..., 147
    lane_map = lanes([np.array([[0.0, 0.0]])], [True])
    # min(3i, 100): i = 0..33 give 3i (sum 3 * 561), i = 34..49 give 100
    assert scene_features(scene(track, lane_map=lane_map))[2] == pytest.approx((3 * 561 + 16 * 100) / 50)
    far = lanes([np.array([[0.0, 150.0], [10.0, 150.0]])], [True])
    assert scene_features(scene(track, lane_map=far))[2] == pytest.approx(100.0)


def test_no_map_or_no_intersection_lane_gives_100() -> None:
    track = polyline([0.0] * 49)
    assert scene_features(scene(track))[2] == 100.0
    assert scene_features(scene(track, lane_map=lanes([track], [False])))[2] == 100.0


def test_lambda_counts_unique_track_ids() -> None:
    track = polyline([0.0] * 49)
    assert scene_features(scene(track, ("av", "o1", "o2")))[3] == 4
    assert scene_features(scene(track, ("av", "o1", "o1")))[3] == 3


def test_features_table_matches_per_scene_features() -> None:
    scenes = [scene(polyline([0.0] * 25 + [90.0] * 24)), scene(polyline([10.0] * 49, 0.3), ("av", "x"))]
    np.testing.assert_array_equal(features_table(scenes), np.stack([scene_features(s) for s in scenes]))


def test_bad_focal_track_raises_data_error_naming_the_file() -> None:
    good = scene(polyline([0.0] * 49), seq="bad")
    gappy = replace(good, valid=np.where(np.arange(NUM_STEPS) == 7, False, good.valid))
    with pytest.raises(DataError, match="bad.csv.*not valid"):
        features_table([gappy])
    short = replace(good, positions=good.positions[:, :20])
    with pytest.raises(DataError, match="shape"):
        features_table([short])


# ---- normalisation, κ, ranks, strata ----------------------------------------------------------------------

THREE = np.array([[0, 2, 100, 5], [1, 4, 50, 10], [2, 10, 0, 15]], float)


def test_kappa_on_three_scene_example() -> None:
    consts = NormConstants.from_features(THREE)
    np.testing.assert_array_equal(consts.fmin, [0, 2, 0, 5])
    np.testing.assert_array_equal(consts.fmax, [2, 10, 100, 15])
    np.testing.assert_allclose(normalise(THREE, consts)[1], [4.5, 2.25, 4.5, 4.5])
    # A: (0 + 0 + (9 - 9) + 0)/4; B: (4.5 + 2.25 + 4.5 + 4.5)/4; C: (9 + 9 + (9 - 0) + 9)/4
    np.testing.assert_allclose(complexity(THREE, consts), [0.0, 3.9375, 9.0])


def test_constant_feature_normalises_to_zero() -> None:
    features = THREE.copy()
    features[:, 0] = 1.0
    features[:, 2] = 100.0
    consts = NormConstants.from_features(features)
    scaled = normalise(features, consts)
    assert (scaled[:, 0] == 0).all() and (scaled[:, 2] == 0).all()
    np.testing.assert_allclose(complexity(features, consts), 0.25 * (scaled[:, 1] + 9 + scaled[:, 3]))


def test_values_outside_the_constants_are_not_clipped() -> None:
    consts = NormConstants.from_features(THREE)
    outside = np.array([[4, 18, -50, 25]], float)  # each one range beyond max (d: below min)
    np.testing.assert_allclose(normalise(outside, consts), [[18, 18, -4.5, 18]])
    assert complexity(outside, consts)[0] == pytest.approx((18 + 18 + 13.5 + 18) / 4)


def test_combine_of_client_min_max_equals_global() -> None:
    rng = np.random.default_rng(3)
    features = rng.normal(size=(60, 4)) * [1, 5, 30, 10]
    clients = np.split(rng.permutation(60), [7, 30, 41])
    combined = NormConstants.combine([NormConstants.from_features(features[c]) for c in clients])
    assert combined == NormConstants.from_features(features)
    with pytest.raises(ValueError):
        NormConstants.combine(
            [NormConstants.from_features(features), NormConstants.from_features(features, s=5)]
        )


def test_norm_constants_dict_round_trip_and_bad_dicts() -> None:
    consts = NormConstants.from_features(THREE)
    assert NormConstants.from_dict(consts.to_dict()) == consts
    for bad in (
        {"fmin": [0, 0, 0], "fmax": [1, 1, 1, 1], "s": 9},
        {"fmin": [0] * 4, "fmax": [1] * 4},
        {"fmin": [2] * 4, "fmax": [1] * 4, "s": 9},
        {"fmin": [0] * 4, "fmax": [1] * 4, "s": 0},
    ):
        with pytest.raises(ValueError):
            NormConstants.from_dict(bad)


def test_rank_edges_are_deciles_with_max_last() -> None:
    kappa = np.arange(1.0, 101.0)
    edges = rank_edges(kappa)
    np.testing.assert_allclose(edges, 1 + 99 * np.arange(1, 11) / 10)  # linear-interpolated percentiles
    assert edges[-1] == 100.0
    np.testing.assert_array_equal(np.bincount(ranks(kappa, edges)), [10] * 10)


def test_rank_boundaries() -> None:
    edges = np.arange(1.0, 11.0)
    kappa = np.array([-5.0, 1.0, 1.5, 3.0, 3.0001, 10.0, 11.0])
    np.testing.assert_array_equal(ranks(kappa, edges), [0, 0, 1, 2, 3, 9, 9])


def test_strata_of_ranks() -> None:
    assert "".join(strata(np.arange(10))) == "EEEMMMMHHH"
    with pytest.raises(ValueError):
        strata(np.array([10]))


# ---- the metadata table -----------------------------------------------------------------------------------


def _corpus() -> tuple[list[Scene], dict[str, str]]:
    scenes, split = [], {}
    for i in range(12):
        headings = [0.0] * 25 + [90.0 * (i % 3 == 0)] * 24
        scenes.append(
            scene(
                polyline(headings, step=0.15 + 0.1 * i),
                ("av",) + tuple(f"o{j}" for j in range(i)),
                seq=f"train{i}",
            )
        )
        split[f"train{i}"] = "train"
    scenes.append(scene(polyline([0.0] * 49, step=5.0), seq="fastval"))  # 50 m/s: beyond every train scene
    split["fastval"] = "val"
    return scenes, split


def test_score_corpus_uses_train_constants_for_every_split() -> None:
    scenes, split = _corpus()
    meta = score_corpus(scenes, split, chunk_size=5)
    assert tuple(meta.columns) == METADATA_COLUMNS and len(meta) == 13
    train_only = score_corpus(scenes[:-1], split)
    pd.testing.assert_frame_equal(meta.iloc[:-1], train_only)  # the val scene changes nothing
    train = meta[meta["split"] == "train"]
    consts = NormConstants.from_features(train[["t", "v", "d", "lambda"]].to_numpy(float))
    np.testing.assert_allclose(
        meta["kappa"], complexity(meta[["t", "v", "d", "lambda"]].to_numpy(float), consts)
    )
    val = meta.set_index("seq_id").loc["fastval"]
    assert val["v"] == pytest.approx(50.0) and val["rank"] == 9 and val["stratum"] == "H"
    np.testing.assert_array_equal(train["rank"], ranks(train["kappa"], rank_edges(train["kappa"])))


def test_metadata_parquet_round_trip_and_bad_files(tmp_path: Path) -> None:
    scenes, split = _corpus()
    meta = score_corpus(scenes, lambda s: split[s.seq_id])
    path = tmp_path / "sub" / "meta.parquet"
    write_metadata(meta, path)
    pd.testing.assert_frame_equal(read_metadata(path), meta, check_dtype=False)
    assert [p.name for p in path.parent.iterdir()] == ["meta.parquet"]  # no temp file left behind
    (tmp_path / "junk.parquet").write_bytes(b"not parquet")
    with pytest.raises(DataError, match="junk.parquet"):
        read_metadata(tmp_path / "junk.parquet")
    write_metadata(meta.drop(columns=["kappa"]), tmp_path / "partial.parquet")
    with pytest.raises(DataError, match="kappa"):
        read_metadata(tmp_path / "partial.parquet")


# ---- versions: derived files of another complexity rule are never reused ----------------------------------


def test_metadata_records_the_complexity_version_and_refuses_others(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    scenes, split = _corpus()
    meta = score_corpus(scenes, split)
    path = tmp_path / "meta.parquet"
    write_metadata(meta, path)
    assert metadata_version(path) == COMPLEXITY_VERSION == "2"
    meta.to_parquet(tmp_path / "unversioned.parquet", index=False)  # as written before versions existed
    assert metadata_version(tmp_path / "unversioned.parquet") is None
    with pytest.raises(StaleMetadataError, match="none recorded"):
        read_metadata(tmp_path / "unversioned.parquet")
    monkeypatch.setattr(complexity_module, "COMPLEXITY_VERSION", "3")
    with pytest.raises(StaleMetadataError, match="version 2.*version 3"):
        read_metadata(path)
    assert issubclass(StaleMetadataError, DataError)


def _write_sequence(path: Path, focal: np.ndarray) -> None:
    """An Argoverse v1 CSV with the AGENT on `focal` ((50, 2)) and the AV standing at (0, 10)."""
    rows = ["TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"]
    for i, (x, y) in enumerate(focal):
        stamp = f"{100 + 0.1 * i:.1f}"
        rows += [f"{stamp},ag,AGENT,{x:.4f},{y:.4f},PIT", f"{stamp},av,AV,0.0,10.0,PIT"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(rows) + "\n")


@pytest.fixture
def tiny_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An Argoverse-format root of 4 train scenes (one L-shaped left turn) and 1 val scene."""
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "home"))
    root = tmp_path / "argo"
    for i in range(4):
        headings = [0.0] * 25 + [90.0 * (i == 0)] * 24
        _write_sequence(root / "train" / "data" / f"{i + 1}.csv", polyline(headings, step=1.5 + 0.5 * i))
    _write_sequence(root / "val" / "data" / "1.csv", polyline([0.0] * 49, step=2.0))
    return root


def test_work_folder_is_keyed_by_the_complexity_version(
    tiny_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from fltp_flower import corpus as corpus_module
    from fltp_flower.data import synthetic

    real = corpus_module.open_corpus(str(tiny_root)).work
    assert corpus_module.open_corpus(str(tiny_root)).work == real  # stable while nothing changes

    def fake_generate(root: Path, preset: str, seed: int = 0, progress: bool = False) -> None:
        Path(root).mkdir(parents=True, exist_ok=True)
        (Path(root) / "synthetic.json").write_text('{"preset": "tiny"}')

    monkeypatch.setattr(synthetic, "generate_dataset", fake_generate)
    synthetic_work = corpus_module.open_corpus("synthetic:tiny").work
    monkeypatch.setattr(complexity_module, "COMPLEXITY_VERSION", "3")
    assert corpus_module.open_corpus(str(tiny_root)).work != real
    assert corpus_module.open_corpus("synthetic:tiny").work != synthetic_work


def test_stale_metadata_in_a_work_folder_is_rebuilt(tiny_root: Path) -> None:
    from fltp_flower.corpus import metadata, open_corpus

    corpus = open_corpus(str(tiny_root))
    fresh = metadata(corpus)
    # t: the L-shaped train scene 1 turns once (θ 0° → 90° at i = 26), the straight ones not
    assert fresh.sort_values(["split", "seq_id"])["t"].tolist() == [1, 0, 0, 0, 0]
    path = corpus.work / "metadata.parquet"
    assert metadata_version(path) == COMPLEXITY_VERSION
    bogus = fresh.assign(t=7)
    for write in (
        lambda: bogus.to_parquet(path, index=False),  # written before versions were recorded
        lambda: pq.write_table(  # written under another version
            pa.Table.from_pandas(bogus, preserve_index=False).replace_schema_metadata(
                {METADATA_VERSION_KEY.encode(): b"1"}
            ),
            path,
        ),
    ):
        write()
        again = metadata(corpus)
        pd.testing.assert_frame_equal(again, fresh)
        assert metadata_version(path) == COMPLEXITY_VERSION
        pd.testing.assert_frame_equal(read_metadata(path), fresh)


def test_real_argoverse_sample_features() -> None:
    files = sorted(SAMPLE_CSVS.glob("*.csv"))
    if not files:
        pytest.skip(f"real Argoverse sample CSVs absent ({SAMPLE_CSVS})")
    from fltp_flower.data.argoverse_v1 import read_sequence_csv

    scenes = [read_sequence_csv(f) for f in files]
    table = features_table(scenes)
    unique_ids = [pd.read_csv(f)["TRACK_ID"].nunique() for f in files]
    np.testing.assert_array_equal(table[:, 3], unique_ids)  # λ straight from the CSV
    assert (table[:, 2] == 100.0).all()  # no map
    turns = table[:, 0]
    assert (turns == np.round(turns)).all() and (turns == 0).any() and (turns >= 1).any()
    assert (turns <= 20).all()  # 39 windows hold at most 20 separate runs
    assert (table[:, 1] >= 0).all() and (table[:, 1] < 40).all()
