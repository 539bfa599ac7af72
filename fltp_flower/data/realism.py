"""Realism measures of scenes: the same numbers for a synthetic source and for real Argoverse v1.1 sequences.

Tracks are smoothed with `scipy.signal.savgol_filter` (window 11 steps = 1.1 s, polyorder 3, per axis) on each
contiguous valid run of at least 11 steps; shorter runs have no smoothed position, velocity or acceleration.
Definitions of every measure: docs/data.md, "Realism measures". The table, figures and the `fltp data realism`
command built on them: `realism_report`.

API: `scene_stats(scene)` (one scene's raw numbers), `collect(scenes)` (a group's samples: arrays, for
histograms), `summarise(samples)` / `measure(scenes)` (a group's measures, `dict[str, float]`).
Shapes: N tracks, T = 50 steps.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from fltp_flower.data.scene import HISTORICAL_STEPS, NUM_STEPS, Scene

SG_WINDOW = 11  # steps (1.1 s)
SG_ORDER = 3
DT = 0.1  # s between steps
STILL_RADIUS_M = 1.0  # "standing still" / "static": never farther than this from the first position
SLOW_MPS = 1.0  # nearly stationary (mean speed), and the least speed with a meaningful heading
TURN_DEG = 30.0  # future manoeuvre: left above +30°, right below -30°
MOVING_MPS = 3.0  # interaction: both tracks this fast; apparent overlap: tracks that ever drive this fast
INTERACTION_M = 2.0
OVERLAP_M = 1.5
MIN_CLOSE_STEPS = 3  # consecutive steps (0.3 s)
STATIC_MIN_STEPS = 10
MANOEUVRES = ("left", "right", "straight", "stationary")


# ----------------------------------------------------------------------------------------------- smoothing
@functools.cache
def sg_operators(length: int) -> np.ndarray:
    """(3, L, L) linear operators of `savgol_filter` on a run of L >= 11 steps: H[d] @ x is the smoothed
    position (d=0), velocity in m/s (d=1) and acceleration in m/s² (d=2) of x (L,) — exactly savgol_filter's
    output, edges (mode "interp") included."""
    eye = np.eye(length)
    return np.stack([savgol_filter(eye, SG_WINDOW, SG_ORDER, deriv=d, delta=DT, axis=0) for d in range(3)])


def valid_runs(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contiguous True runs of `valid` (N, T): (R,) track rows, (R,) first steps, (R,) lengths, row-major."""
    n, t = valid.shape
    padded = np.zeros((n, t + 2), np.int8)
    padded[:, 1:-1] = valid
    step = np.diff(padded, axis=1)
    rows, starts = np.nonzero(step == 1)
    _, stops = np.nonzero(step == -1)
    return rows, starts, stops - starts


@dataclass(frozen=True)
class Smoothed:
    """Savitzky–Golay estimates of every track, NaN off the valid runs of >= 11 steps.

    Attributes:
        position: (N, T, 2) m. velocity: (N, T, 2) m/s. acceleration: (N, T, 2) m/s².
        covered: (N, T) bool, True where the step lies on a run of >= 11 valid steps.
        runs: (N,) int, number of valid runs of each track (a track with a gap has more than one).
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    covered: np.ndarray
    runs: np.ndarray


def smooth_tracks(positions: np.ndarray, valid: np.ndarray) -> Smoothed:
    """Smooth positions (N, T, 2) on the valid runs (valid (N, T)) of >= 11 steps, one matmul per distinct
    run length."""
    n, t = valid.shape
    out = np.full((3, n, t, 2), np.nan)
    rows, starts, lengths = valid_runs(valid)
    long = lengths >= SG_WINDOW
    for length in np.unique(lengths[long]):
        pick = long & (lengths == length)
        r = rows[pick][:, None]
        steps = starts[pick][:, None] + np.arange(length)  # (R, L)
        x = positions[r, steps].transpose(1, 0, 2).reshape(length, -1)  # (L, R*2)
        y = (sg_operators(int(length)).reshape(3 * length, length) @ x).reshape(3, length, -1, 2)
        out[:, r, steps] = y.transpose(0, 2, 1, 3)  # (3, R, L, 2)
    return Smoothed(out[0], out[1], out[2], ~np.isnan(out[0, ..., 0]), np.bincount(rows, minlength=n))


# ------------------------------------------------------------------------------------------ one scene
def _jitter(positions: np.ndarray, sm: Smoothed) -> np.ndarray:
    """(N,) per-axis RMS of raw minus smoothed positions over the covered steps (NaN: no run of >= 11)."""
    res = np.where(sm.covered[..., None], positions - np.nan_to_num(sm.position), 0.0)
    count = sm.covered.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, np.sqrt((res**2).sum((1, 2)) / (2 * count)), np.nan)


def _net_heading_change(velocity: np.ndarray) -> float:
    """Net change (rad, + = left/counter-clockwise) of the unwrapped heading of velocity (K, 2) over its
    samples faster than 1 m/s, first to last; NaN with fewer than two such samples."""
    fast = velocity[np.hypot(velocity[:, 0], velocity[:, 1]) > SLOW_MPS]
    if len(fast) < 2:
        return math.nan
    heading = np.unwrap(np.arctan2(fast[:, 1], fast[:, 0]))
    return float(heading[-1] - heading[0])


def constant_velocity_errors(xy: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    """(ADE, FDE) in m of the project's constant-velocity baseline for one track (xy (T, 2), valid (T,)).

    The same definition as `hivt_features.constant_velocity_prediction` + `models.metrics` (the
    "constant-velocity" row of `fltp evaluate`): velocity = difference of the last two valid historical
    positions over their step gap, extrapolated from the step-19 position; ADE = mean L2 error over the
    valid future steps, FDE = L2 error at the last valid one. NaN when step 19, a second historical step or
    every future step is missing (the project cannot score such a track either).
    """
    hist = np.flatnonzero(valid[:HISTORICAL_STEPS])
    future = np.flatnonzero(valid[HISTORICAL_STEPS:])
    if len(hist) < 2 or hist[-1] != HISTORICAL_STEPS - 1 or len(future) == 0:
        return math.nan, math.nan
    last, prev = hist[-1], hist[-2]
    velocity = (xy[last] - xy[prev]) / (last - prev)
    ahead = (future + 1)[:, None]
    errors = np.hypot(*(xy[last] + velocity * ahead - xy[HISTORICAL_STEPS + future]).T)
    return float(errors.mean()), float(errors[-1])


def _close_pairs(positions: np.ndarray, valid: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray,
                                                                                   np.ndarray]:
    """Pairs i < j of tracks whose valid-position bounding boxes come within `radius` (the prefilter), with
    their (P, T) centre distances at the steps where both are valid (inf elsewhere)."""
    x, y = positions[..., 0], positions[..., 1]
    lo_x, hi_x = np.where(valid, x, np.inf).min(1), np.where(valid, x, -np.inf).max(1)
    lo_y, hi_y = np.where(valid, y, np.inf).min(1), np.where(valid, y, -np.inf).max(1)
    near = ((lo_x[:, None] - radius <= hi_x[None, :]) & (lo_x[None, :] - radius <= hi_x[:, None])
            & (lo_y[:, None] - radius <= hi_y[None, :]) & (lo_y[None, :] - radius <= hi_y[:, None]))
    i, j = np.nonzero(np.triu(near, k=1))
    d = np.hypot(*(positions[i] - positions[j]).transpose(2, 0, 1))
    return i, j, np.where(valid[i] & valid[j], d, np.inf)


def _any_consecutive(mask: np.ndarray, k: int = MIN_CLOSE_STEPS) -> bool:
    """Whether any row of mask (P, T) has k consecutive True steps."""
    if mask.shape[0] == 0:
        return False
    run = mask[:, : mask.shape[1] - k + 1].copy()
    for shift in range(1, k):
        run &= mask[:, shift : mask.shape[1] - k + 1 + shift]
    return bool(run.any())


def pair_flags(positions: np.ndarray, valid: np.ndarray, sm: Smoothed) -> tuple[bool, bool]:
    """(interaction, apparent overlap) of one scene (positions (N, T, 2), valid (N, T)).

    Interaction: two tracks both faster than 3 m/s (smoothed) at the same steps, centres < 2 m apart for >= 3
    consecutive such steps. Apparent overlap: two vehicle tracks (smoothed speed ever > 3 m/s) with centres
    < 1.5 m apart for >= 3 consecutive steps. Centres are the raw positions.
    """
    i, j, dist = _close_pairs(positions, valid, INTERACTION_M)
    speed = np.hypot(sm.velocity[..., 0], sm.velocity[..., 1])  # NaN off runs: comparisons are False
    moving = speed > MOVING_MPS
    with np.errstate(invalid="ignore"):
        vehicle = np.where(sm.covered, speed, -np.inf).max(1) > MOVING_MPS
    interaction = _any_consecutive((dist < INTERACTION_M) & moving[i] & moving[j])
    both = vehicle[i] & vehicle[j]
    overlap = _any_consecutive(dist[both] < OVERLAP_M)
    return interaction, overlap


def scene_stats(scene: Scene) -> dict[str, float | np.ndarray]:
    """One scene's raw numbers: scalars (focal measures NaN unless the focal track is valid at all 50 steps)
    and per-OTHERS-track arrays (keys `others_*`)."""
    pos, valid = scene.positions, scene.valid
    sm = smooth_tracks(pos, valid)
    jitter = _jitter(pos, sm)
    a, av = scene.agent_index, scene.av_index
    others = np.flatnonzero(scene.object_types == "OTHERS")
    out: dict[str, float | np.ndarray] = {"tracks": float(len(np.unique(scene.track_ids))),
                                          "others_tracks": float(len(others)), "av_jitter": float(jitter[av])}

    focal_full = bool(valid[a].all())
    out["focal_complete"] = float(focal_full)
    focal = dict.fromkeys(("focal_jitter", "focal_still", "focal_mean_speed", "focal_acc", "focal_heading",
                           "cv_ade", "cv_fde"), math.nan)
    manoeuvre = ""
    if focal_full:
        s, v, acc = sm.position[a], sm.velocity[a], sm.acceleration[a]
        focal["focal_jitter"] = float(jitter[a])
        focal["focal_still"] = float(np.hypot(*(s - s[0]).T).max() <= STILL_RADIUS_M)
        focal["focal_mean_speed"] = float(np.hypot(*np.diff(s, axis=0).T).sum() / ((NUM_STEPS - 1) * DT))
        focal["focal_acc"] = float(np.median(np.hypot(*acc.T)))
        focal["focal_heading"] = abs(math.degrees(_net_heading_change(v)))
        focal["cv_ade"], focal["cv_fde"] = constant_velocity_errors(pos[a], valid[a])
        end_obs, end_fut = HISTORICAL_STEPS - 1, NUM_STEPS - 1
        if min(np.hypot(*v[end_obs]), np.hypot(*v[end_fut])) < SLOW_MPS:
            manoeuvre = "stationary"
        else:
            turn = math.degrees(_net_heading_change(v[end_obs:]))
            manoeuvre = "left" if turn > TURN_DEG else "right" if turn < -TURN_DEG else "straight"
    out.update(focal)
    for name in MANOEUVRES:
        out[f"manoeuvre_{name}"] = float(manoeuvre == name) if focal_full else math.nan

    out["interaction"], out["overlap"] = map(float, pair_flags(pos, valid, sm))

    # OTHERS: distance to the AV, jitter, static share, fragments, gaps
    both = valid[others] & valid[av]
    d_av = np.hypot(*(pos[others] - pos[av]).transpose(2, 0, 1))
    out["others_max_dist_av"] = float(d_av[both].max()) if both.any() else math.nan
    out["others_jitter"] = jitter[others][~np.isnan(jitter[others])]
    count = valid[others].sum(1)
    est = np.where(sm.covered[others][..., None], sm.position[others], pos[others])  # smoothed, else raw
    first = est[np.arange(len(others)), np.argmax(valid[others], axis=1)]
    drift = np.where(valid[others], np.hypot(*(est - first[:, None]).transpose(2, 0, 1)), 0.0)
    out["others_static"] = (drift.max(1, initial=0.0) <= STILL_RADIUS_M)[count >= STATIC_MIN_STEPS].astype(float)
    out["others_valid_steps"] = count.astype(float)
    out["others_gap"] = (sm.runs[others] > 1).astype(float)

    # timestamps and held positions
    out["timestamp_std_ms"] = float(np.std(np.diff(scene.timestamps) * 1000.0))
    pairs = valid[:, 1:] & valid[:, :-1]
    held = pairs & (pos[:, 1:] == pos[:, :-1]).all(-1)
    out["focal_held"], out["focal_steps"] = float(held[a].sum()), float(pairs[a].sum())
    out["others_held"], out["others_steps"] = float(held[others].sum()), float(pairs[others].sum())
    return out


# ---------------------------------------------------------------------------------------------- a group
def collect(scenes: Iterable[Scene]) -> dict[str, np.ndarray]:
    """A group's samples: each scalar of `scene_stats` as an (S,) array over the S scenes, each per-track
    array concatenated over the scenes."""
    rows = [scene_stats(s) for s in scenes]
    if not rows:
        return {}
    return {k: (np.concatenate([r[k] for r in rows]) if isinstance(rows[0][k], np.ndarray)
                else np.array([r[k] for r in rows], dtype=float)) for k in rows[0]}


def _pct(x: np.ndarray, q: float) -> float:
    x = x[~np.isnan(x)]
    return float(np.percentile(x, q)) if x.size else math.nan


def _mean(x: np.ndarray) -> float:
    x = x[~np.isnan(x)]
    return float(x.mean()) if x.size else math.nan


def _ratio(num: np.ndarray, den: np.ndarray) -> float:
    return float(num.sum() / den.sum()) if den.sum() > 0 else math.nan


def summarise(samples: Mapping[str, np.ndarray]) -> dict[str, float]:
    """A group's measures from its `collect` samples (names as in `realism_report.TABLE_ROWS`; NaN where undefined)."""
    if not samples:
        return {"scenes": 0.0}
    s = samples
    fragments = s["others_valid_steps"][s["others_valid_steps"] < NUM_STEPS]
    out = {
        "scenes": float(len(s["tracks"])),
        "focal_complete": _mean(s["focal_complete"]),
        "focal_jitter_p50": _pct(s["focal_jitter"], 50), "focal_jitter_p90": _pct(s["focal_jitter"], 90),
        "others_jitter_p50": _pct(s["others_jitter"], 50), "av_jitter_p50": _pct(s["av_jitter"], 50),
        "focal_still": _mean(s["focal_still"]),
        "focal_nearly_stationary": _mean(np.where(np.isnan(s["focal_mean_speed"]), np.nan,
                                                  s["focal_mean_speed"] < SLOW_MPS)),
        **{f"focal_mean_speed_p{q}": _pct(s["focal_mean_speed"], q) for q in (10, 50, 90)},
        **{f"focal_acc_p{q}": _pct(s["focal_acc"], q) for q in (50, 90)},
        **{f"focal_heading_p{q}": _pct(s["focal_heading"], q) for q in (50, 90)},
        **{f"manoeuvre_{m}": _mean(s[f"manoeuvre_{m}"]) for m in MANOEUVRES},
        "cv_ade": _mean(s["cv_ade"]), "cv_fde": _mean(s["cv_fde"]),
        "tracks_p50": _pct(s["tracks"], 50), "tracks_p90": _pct(s["tracks"], 90),
        "others_tracks_p50": _pct(s["others_tracks"], 50),
        "interaction": _mean(s["interaction"]), "overlap": _mean(s["overlap"]),
        "others_static": _mean(s["others_static"]),
        "others_max_dist_av_p50": _pct(s["others_max_dist_av"], 50),
        "others_max_dist_av_p90": _pct(s["others_max_dist_av"], 90),
        "fragment_share": _mean(s["others_valid_steps"] < NUM_STEPS) if len(s["others_valid_steps"]) else math.nan,
        "fragment_length_p50": _pct(fragments, 50),
        "gap_share": _mean(s["others_gap"]),
        "timestamp_std_ms_p50": _pct(s["timestamp_std_ms"], 50),
        "focal_held": _ratio(s["focal_held"], s["focal_steps"]),
        "others_held": _ratio(s["others_held"], s["others_steps"]),
    }
    return out


def measure(scenes: Iterable[Scene]) -> dict[str, float]:
    """A group's measures (see `summarise`)."""
    return summarise(collect(scenes))
