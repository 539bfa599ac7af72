"""`fltp_flower.data.realism` and `realism_report`: every measure on hand-made scenes with a known answer, the
smoothing against scipy's savgol_filter, the constant-velocity baseline against the project's, and
`fltp data realism` end to end."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import savgol_filter
from typer.testing import CliRunner

from fltp_flower.data.realism import _close_pairs, measure, scene_stats, smooth_tracks
from fltp_flower.data.realism_report import FIGURES, REAL_LABEL, TABLE_ROWS
from fltp_flower.data.scene import NUM_STEPS, Scene

T = np.arange(NUM_STEPS) * 0.1  # (50,) seconds
FULL = np.ones(NUM_STEPS, bool)
FAR_AV = np.stack([np.full(NUM_STEPS, 0.0), np.full(NUM_STEPS, 500.0)], -1)  # parked, far from everything


def line(x0: float, y0: float, vx: float, vy: float = 0.0) -> np.ndarray:
    """(50, 2) constant-velocity track."""
    return np.stack([x0 + vx * T, y0 + vy * T], -1)


def scene_of(tracks: list[np.ndarray], valid: list[np.ndarray] | None = None, scene_factory=None, **kw) -> Scene:
    """A Scene from (50, 2) tracks: tracks[0] the AGENT, tracks[1] the AV, the rest OTHERS."""
    pos = np.stack(tracks)
    val = np.stack(valid) if valid is not None else np.ones(pos.shape[:2], bool)
    return scene_factory(pos, val, **kw)


def test_smoothing_is_savgol_filter_on_each_run_of_at_least_11_steps() -> None:
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(3, NUM_STEPS, 2)).cumsum(1)
    valid = np.zeros((3, NUM_STEPS), bool)
    valid[0] = True
    valid[1, :15] = valid[1, 20:] = True  # runs of 15 and 30 steps
    valid[2, 5:15] = True  # a run of 10: too short to smooth
    sm = smooth_tracks(pos, valid)
    for track, runs in ((0, [(0, 50)]), (1, [(0, 15), (20, 50)])):
        for a, b in runs:
            for d, got in enumerate((sm.position, sm.velocity, sm.acceleration)):
                want = savgol_filter(pos[track, a:b], 11, 3, deriv=d, delta=0.1, axis=0)
                np.testing.assert_allclose(got[track, a:b], want, atol=1e-9)
    assert np.isnan(sm.position[1, 15:20]).all() and np.isnan(sm.velocity[2]).all()
    assert sm.covered.sum(1).tolist() == [50, 45, 0]
    assert sm.runs.tolist() == [1, 2, 1]


def test_jitter_of_white_noise_is_the_savgol_residual_rms(scene_factory) -> None:
    sigma = 0.1
    h = savgol_filter(np.eye(NUM_STEPS), 11, 3, axis=0)  # the smoother as a matrix (x -> h @ x)
    expected = sigma * math.sqrt(((np.eye(NUM_STEPS) - h) ** 2).sum() / NUM_STEPS)
    # interior points keep 1 - 89/429 of the noise variance (cubic, 11 points); edge points less
    assert 0.8 * sigma < expected < sigma * math.sqrt(1 - 89 / 429)
    rng = np.random.default_rng(1)
    scenes = [scene_of([line(0, 0, 10) + rng.normal(0, sigma, (NUM_STEPS, 2)), FAR_AV,
                        line(0, 20, 5) + rng.normal(0, 2 * sigma, (NUM_STEPS, 2))], scene_factory=scene_factory)
              for _ in range(300)]
    m = measure(scenes)
    assert m["focal_jitter_p50"] == pytest.approx(expected, rel=0.03)
    assert m["others_jitter_p50"] == pytest.approx(2 * expected, rel=0.03)
    assert m["av_jitter_p50"] == pytest.approx(0.0, abs=1e-9)  # a parked AV without noise
    assert m["focal_jitter_p90"] > m["focal_jitter_p50"] * 1.03
    assert m["focal_still"] == 0.0 and m["focal_mean_speed_p50"] == pytest.approx(10.0, rel=0.01)


def test_speeds_standing_still_stationary_and_held_positions(scene_factory) -> None:
    speeds = [0.0, 0.5, 5.0, 10.0, 20.0]
    scenes = [scene_of([line(0, 0, v), FAR_AV, line(0, 30, 8)], scene_factory=scene_factory) for v in speeds]
    m = measure(scenes)
    assert [m["focal_mean_speed_p10"], m["focal_mean_speed_p50"], m["focal_mean_speed_p90"]] == pytest.approx(
        [0.2, 5.0, 16.0])  # numpy's linear percentiles of the five speeds
    assert m["focal_still"] == pytest.approx(1 / 5)  # 0.5 m/s for 4.9 s drifts 2.45 m: not standing still
    assert m["focal_nearly_stationary"] == pytest.approx(2 / 5)
    assert m["manoeuvre_stationary"] == pytest.approx(2 / 5) and m["manoeuvre_straight"] == pytest.approx(3 / 5)
    assert m["focal_heading_p50"] == pytest.approx(0.0, abs=1e-6)  # the slow ones have no heading at all
    assert m["focal_acc_p90"] == pytest.approx(0.0, abs=1e-9)
    assert m["cv_ade"] == pytest.approx(0.0, abs=1e-9) and m["cv_fde"] == pytest.approx(0.0, abs=1e-9)
    assert m["focal_held"] == pytest.approx(49 / (5 * 49))  # only the 0 m/s focal repeats its position
    assert m["others_held"] == 0.0
    still = scene_of([np.full((NUM_STEPS, 2), 3.0) + np.random.default_rng(2).normal(0, 0.05, (NUM_STEPS, 2)),
                      FAR_AV, line(0, 30, 8)], scene_factory=scene_factory)
    assert scene_stats(still)["focal_still"] == 1.0


def turning(total_deg: float, speed: float = 8.0) -> np.ndarray:
    """(50, 2) heading 0 up to step 20, turning by `total_deg` (linearly) until step 35, then straight."""
    heading = np.radians(total_deg) * np.clip((np.arange(NUM_STEPS) - 20) / 15, 0, 1)
    steps = speed * 0.1 * np.stack([np.cos(heading), np.sin(heading)], -1)
    return np.concatenate([[[0.0, 0.0]], np.cumsum(steps, 0)[:-1]])


def test_future_manoeuvres_and_heading_change(scene_factory) -> None:
    kinds = {}
    for deg in (90.0, -90.0, 20.0):
        kinds[deg] = scene_stats(scene_of([turning(deg), FAR_AV, line(0, 80, 8)], scene_factory=scene_factory))
    assert kinds[90.0]["manoeuvre_left"] == 1.0 and kinds[-90.0]["manoeuvre_right"] == 1.0
    assert kinds[20.0]["manoeuvre_straight"] == 1.0
    assert kinds[90.0]["focal_heading"] == pytest.approx(90.0, abs=1.0)
    assert kinds[-90.0]["focal_heading"] == pytest.approx(90.0, abs=1.0)  # the absolute change
    assert kinds[20.0]["focal_heading"] == pytest.approx(20.0, abs=1.0)
    m = measure([scene_of([turning(d), FAR_AV, line(0, 80, 8)], scene_factory=scene_factory)
                 for d in (90.0, -90.0, 20.0, 150.0)])
    assert [m[f"manoeuvre_{k}"] for k in ("left", "right", "straight", "stationary")] == [0.5, 0.25, 0.25, 0.0]


def test_constant_velocity_errors_of_an_accelerating_focal(scene_factory) -> None:
    a = 2.0  # m/s² from step 19 on, after 10 m/s constant: the baseline misses by a/2 (0.1 k)² at step 19+k
    k = np.clip(np.arange(NUM_STEPS) - 19, 0, None) * 0.1
    focal = line(0, 0, 10) + np.stack([0.5 * a * k**2, np.zeros(NUM_STEPS)], -1)
    m = measure([scene_of([focal, FAR_AV, line(0, 30, 8)], scene_factory=scene_factory)])
    assert m["cv_ade"] == pytest.approx(0.005 * a * 31 * 61 / 6)  # mean of 0.005 a k², k = 1..30
    assert m["cv_fde"] == pytest.approx(0.005 * a * 900)


def test_constant_velocity_is_the_projects_baseline(argoverse_csvs: list[Path]) -> None:
    from fltp_flower.data.argoverse_v1 import read_sequence_csv
    from fltp_flower.data.hivt_features import hivt_sample
    from fltp_flower.evaluation import constant_velocity_metrics

    scenes = [read_sequence_csv(f) for f in argoverse_csvs[:10]]
    project = constant_velocity_metrics([hivt_sample(s) for s in scenes])
    m = measure(scenes)
    assert m["cv_ade"] == pytest.approx(project["minADE"], rel=1e-4)
    assert m["cv_fde"] == pytest.approx(project["minFDE"], rel=1e-4)


def pair_scene(a: np.ndarray, b: np.ndarray, scene_factory) -> dict:
    return scene_stats(scene_of([line(0, -500, 10), FAR_AV, a, b], scene_factory=scene_factory))


@pytest.mark.parametrize(("a", "b", "interaction", "overlap"), [
    (line(0, 0, 10), line(1, 0, 9), True, True),  # one drives through the other: < 1.5 m for 2.5 s
    (line(0, 0, 10), line(0, 3.5, 10), False, False),  # side by side in the next lane
    (line(0, 0, 10), line(0, 1.8, 10), True, False),  # side by side, 1.8 m: close, not overlapping
    (line(0, 0, 0), line(1, 0, 0), False, False),  # parked 1 m apart: neither moving nor vehicles
    (line(-24.5, 0, 10), line(24.5, 0, -10), False, False),  # head-on, < 1.5 m at only 2 steps
    (line(-12.5, 0, 5), line(12.5, 0, -5), True, True),  # head-on slower: < 1.5 m at 3 steps
])
def test_interaction_and_apparent_overlap(a, b, interaction, overlap, scene_factory) -> None:
    stats = pair_scene(a, b, scene_factory)
    assert (stats["interaction"], stats["overlap"]) == (float(interaction), float(overlap))


def test_pair_prefilter_keeps_every_close_pair() -> None:
    rng = np.random.default_rng(3)
    n = 80
    pos = rng.uniform(0, 60, (n, 1, 2)) + rng.normal(0, 0.8, (n, NUM_STEPS, 2)).cumsum(1)
    valid = rng.random((n, NUM_STEPS)) < 0.7
    i, j, dist = _close_pairs(pos, valid, 2.0)
    kept = set(zip(i.tolist(), j.tolist()))
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)  # (n, n, T)
    close = ((d < 2.0) & valid[:, None] & valid[None]).any(-1)
    want = {(a, b) for a, b in zip(*np.nonzero(np.triu(close, 1)))}
    assert want and want <= kept and len(kept) < n * (n - 1) // 2
    row = {p: r for r, p in enumerate(zip(i.tolist(), j.tolist()))}
    a, b = next(iter(want))
    np.testing.assert_allclose(dist[row[(a, b)]], np.where(valid[a] & valid[b], d[a, b], np.inf))


def test_fragments_gaps_static_and_distance_to_av(scene_factory) -> None:
    av = np.zeros((NUM_STEPS, 2))
    full = line(5, 0, 10)  # 54 m from the AV at the last step
    frag = np.tile([30.0, 0.0], (NUM_STEPS, 1))  # parked, seen at steps 5..14 only
    gap = line(-3, 2, 5)  # seen at 0..19 and 30..49
    short = line(-5, -5, 1)  # seen at 0..4 only
    valid = [FULL, FULL, FULL, (T >= 0.45) & (T < 1.45), (T < 1.95) | (T > 2.95), T < 0.45]
    stats = scene_stats(scene_of([line(0, -300, 10), av, full, frag, gap, short], valid, scene_factory))
    assert stats["others_valid_steps"].tolist() == [50, 10, 40, 5]
    m = measure([scene_of([line(0, -300, 10), av, full, frag, gap, short], valid, scene_factory)])
    assert m["fragment_share"] == pytest.approx(3 / 4)
    assert m["fragment_length_p50"] == 10.0
    assert m["gap_share"] == pytest.approx(1 / 4)
    assert m["others_static"] == pytest.approx(1 / 3)  # of the three tracks with >= 10 steps, the parked one
    assert m["others_max_dist_av_p50"] == pytest.approx(54.0)
    assert m["tracks_p50"] == 6 and m["others_tracks_p50"] == 4


def test_timestamp_jitter_and_held_positions(scene_factory) -> None:
    focal = line(0, 0, 10)
    focal[10:15] = focal[9]  # held for 5 steps
    scene = scene_of([focal, FAR_AV, line(0, 30, 8), np.tile([7.0, 7.0], (NUM_STEPS, 1))],
                     scene_factory=scene_factory)
    stamps = 1000.0 + np.concatenate([[0.0], np.cumsum(np.where(np.arange(49) % 2 == 0, 0.09, 0.11))])
    scene = dataclasses.replace(scene, timestamps=stamps)
    m = measure([scene])
    assert m["timestamp_std_ms_p50"] == pytest.approx(20 * math.sqrt(25 * 24) / 49, rel=1e-6)  # 90/110 ms
    assert m["focal_held"] == pytest.approx(5 / 49)
    assert m["others_held"] == pytest.approx(49 / 98)  # one parked OTHERS, one moving


def test_cli_realism_on_the_real_csvs(argoverse_csvs: list[Path], tmp_path: Path) -> None:
    from fltp_flower.cli import app

    folder = tmp_path / "csvs"
    folder.mkdir()
    for f in argoverse_csvs[:12]:
        shutil.copy(f, folder / f.name)
    (folder / "999.csv").write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n1,a,AV,0,0,PIT\n")
    out = tmp_path / "out"
    runner = CliRunner()
    result = runner.invoke(app, ["data", "realism", str(folder), "--against", "none", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "skipped 1 bad file(s)" in result.stderr and "999.csv" in result.stderr
    lines = [ln for ln in result.stdout.splitlines() if ln.startswith("| ")]
    cities = sorted({_city(f) for f in argoverse_csvs[:12]})
    assert lines[0] == "| measure | " + " | ".join(cities) + " |"
    assert set(lines[1]) == set("| -")
    rows = {ln.split(" | ")[0][2:]: ln.strip(" |").split(" | ")[1:] for ln in lines[2:]}
    assert list(rows) == [label for label, _ in TABLE_ROWS]
    assert sum(int(c) for c in rows["scenes"]) == 12
    manoeuvres = next(label for label, _ in TABLE_ROWS if label.startswith("future manoeuvre"))
    assert all(len(cell.split(" / ")) == 4 for cell in rows[manoeuvres])  # left / right / straight / stationary
    assert "savgol_filter" in result.stdout
    report = json.loads((out / "realism.json").read_text())
    assert report["columns"] == cities and report["bad_files"]["source"][0]["path"].endswith("999.csv")
    assert sum(report["measures"][c]["scenes"] for c in cities) == 12
    assert (out / "realism.md").read_text().startswith("| measure |")
    for stem in FIGURES:
        png = out / f"{stem}.png"
        assert png.stat().st_size > 5000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp file left

    (folder / "999.csv").unlink()  # so that the subsample below reads only good files
    both = runner.invoke(app, ["data", "realism", str(folder), "--against", str(folder), "--max-scenes", "2"])
    assert both.exit_code == 0, both.output
    head = next(ln for ln in both.stdout.splitlines() if ln.startswith("| measure"))
    assert head == "| measure | " + " | ".join([*cities, REAL_LABEL]) + " |"
    scenes = next(ln for ln in both.stdout.splitlines() if ln.startswith("| scenes"))
    assert scenes == "| scenes | " + " | ".join(["2"] * len(cities) + [str(2 * len(cities))]) + " |"


def _city(path: Path) -> str:
    return path.read_text().splitlines()[1].rsplit(",", 1)[1]


def test_sources_splits_and_the_even_subsample_per_city(tmp_path: Path) -> None:
    from fltp_flower.data.errors import DataError
    from fltp_flower.data.realism_report import sequence_files, subsample_by_city

    def write(path: Path, city: str) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n1,a,AV,0,0,{city}\n")
        return path

    train = [write(tmp_path / "root" / "train" / "data" / f"{i}.csv", "PIT" if i % 3 else "MIA") for i in range(1, 31)]
    val = [write(tmp_path / "root" / "val" / "data" / f"{i}.csv", "MIA") for i in (2, 10)]
    root = tmp_path / "root"
    assert sequence_files(root, "train") == train  # numeric order, not 1, 10, 11, ...
    assert sequence_files(root, "val") == val and sequence_files(root, "all") == train + val
    assert sequence_files(root / "val" / "data") == val  # a folder holding the CSVs directly
    with pytest.raises(DataError):
        sequence_files(tmp_path / "root" / "train")  # neither layout
    picked = subsample_by_city(train, 5)
    pit = [f for f in train if int(f.stem) % 3]
    mia = [f for f in train if not int(f.stem) % 3]
    assert [f for f in picked if f in pit] == [pit[i] for i in (0, 4, 8, 12, 16)]  # every 4th of 20
    assert [f for f in picked if f in mia] == [mia[i] for i in (0, 2, 4, 6, 8)]  # every 2nd of 10
    assert subsample_by_city(train, 600) == train
