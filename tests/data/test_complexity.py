"""Scene complexity (SPEC §5) on hand-built scenes with hand-computed answers."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from support.sample_data import SAMPLE_CSVS

from fltp_flower.data.complexity import (
    METADATA_COLUMNS,
    NormConstants,
    complexity,
    features_table,
    normalise,
    rank_edges,
    ranks,
    read_metadata,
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


def turns_of(headings: list[float], step: float = 1.0) -> int:
    assert len(headings) == NUM_STEPS - 1
    return int(scene_features(scene(polyline(headings, step)))[0])


# ---- t: left turns ----------------------------------------------------------------------------------------


def test_straight_track_has_no_left_turn() -> None:
    assert turns_of([37.0] * 49) == 0


def test_l_shaped_left_turn_counts_once() -> None:
    assert turns_of([0.0] * 25 + [90.0] * 24) == 1


def test_two_separated_left_turns_count_twice() -> None:
    # corners at displacement 15 and 35: windows i = 5..14 and 25..34, with a gap between them
    assert turns_of([0.0] * 15 + [90.0] * 20 + [180.0] * 14) == 2


def test_two_close_left_turns_merge_into_one_run() -> None:
    assert turns_of([0.0] * 20 + [90.0] * 5 + [180.0] * 24) == 1


def test_right_turn_is_not_a_left_turn() -> None:
    assert turns_of([0.0] * 25 + [-90.0] * 24) == 0


def test_turn_threshold_is_30_degrees_per_second() -> None:
    # heading grows 2.5 deg/step: 25 deg per 10-step window (no turn); 4 deg/step: 40 deg (one run)
    assert turns_of([2.5 * i for i in range(49)]) == 0
    assert turns_of([4.0 * i for i in range(49)]) == 1


def test_left_turn_through_plus_minus_180_is_unwrapped() -> None:
    # heading 150 -> 270 deg counter-clockwise crosses atan2's wrap at 180 deg
    assert turns_of([150.0] * 15 + [150.0 + 6.0 * i for i in range(1, 21)] + [270.0] * 14) == 1


def test_standing_still_then_moving_takes_the_first_moving_heading() -> None:
    # 20 jitter steps of 5 cm pointing east, then 1 m steps north: jitter headings are replaced by north
    assert turns_of([0.0] * 20 + [90.0] * 29, step=1.0) == 1  # control: the same headings moving do turn
    track = np.concatenate([polyline([0.0] * 20, step=0.05), polyline([90.0] * 29, start=(1.0, 0.0))[1:]])
    assert scene_features(scene(track))[0] == 0


def test_pause_holds_the_previous_heading() -> None:
    # moving east, a pause whose 5 cm jitter points north then west, then east again: no left turn
    east = polyline([0.0] * 15)
    pause = polyline([90.0] * 5 + [180.0] * 5, step=0.05, start=east[-1])[1:]
    rest = polyline([0.0] * 24, start=pause[-1])[1:]
    track = np.concatenate([east, pause, rest])
    assert scene_features(scene(track))[0] == 0


def test_track_that_never_moves_has_no_turns_and_zero_speed() -> None:
    features = scene_features(scene(np.zeros((NUM_STEPS, 2))))
    assert features[0] == 0 and features[1] == 0.0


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
    meta.drop(columns=["kappa"]).to_parquet(tmp_path / "partial.parquet")
    with pytest.raises(DataError, match="kappa"):
        read_metadata(tmp_path / "partial.parquet")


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
