"""The sensor of the synthetic scenes: what a tracker on the AV reports of a scene's ground truth.

The model imitates a tracker on the AV:
- range: bodies within SENSOR_RANGE of the AV (or FOCAL_RANGE of the focal agent) can be seen;
- detection: a two-state (seen / missing) Markov chain per body. Not occluded, its seen share falls with
  distance (DETECT_NEAR up to DETECT_FULL_M, DETECT_AT_RANGE at SENSOR_RANGE) and seen spells shorten (mean
  1 / LOSE_NEAR steps near, 1 / LOSE_FAR at range); while a nearer vehicle's box covers the body's bearing from
  the AV (`occluded`) its seen share is OCCLUDED_DETECT times lower and P(seen -> missing) at least
  LOSE_OCCLUDED;
- coasting: a miss of up to COAST_STEPS steps between two detections is bridged, the tracker repeating the
  last position (held positions); a longer miss ends the track, and the body goes on under a new track id
  when seen again, as it does at random (SWITCH_RATE per step). The k-th track of body uid has the id
  `track_id(uid + k * SWITCH_STRIDE)`: ids are never reused for another body;
- noise: a per-track scale drawn from a lognormal (the same model for AGENT and OTHERS, growing with the
  distance to the AV and with speed) on a mix of a fast and a slow AR(1) process; the AV's (localisation)
  grows with its speed (AV_NOISE_PER_MPS);
- time: each of the 50 timestamps is off the 10 Hz grid by a few ms (TIME_JITTER, as in Argoverse v1.1), and
  positions are ground truth at those times.
The AV and the focal AGENT are valid at all 50 steps under their own ids (the AGENT's short misses give
held positions as for any track, its longer ones none). `noise=False` gives ground-truth positions (also
where a track coasts) and timestamps on the grid, but draws the same random numbers, so tracks, ids and
validity are the same as with noise.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from fltp_flower.data.synthetic.traffic import DT, VEHICLE_LENGTH, VEHICLE_WIDTH

SENSOR_RANGE = 100.0  # m around the AV
FOCAL_RANGE = 30.0  # m around the focal agent (also tracked)


# detection: a seen / missing Markov chain per body (column); P(seen -> missing) = lose and
# P(missing -> seen) = lose * p / (1 - p) (at most 1), so that the seen share is the detection probability p
DETECT_NEAR = 0.995  # detection probability up to DETECT_FULL_M ...
DETECT_FULL_M = 35.0  # m
DETECT_AT_RANGE = 0.1  # ... falling linearly to this at SENSOR_RANGE
LOSE_NEAR = 0.015  # P(seen -> missing) per step up to DETECT_FULL_M (1-step misses: held positions) ...
LOSE_FAR = 0.1  # ... rising linearly to this at SENSOR_RANGE (seen spells of ~10 steps at range)
OCCLUDED_DETECT = 0.4  # while occluded the detection probability is this times the unoccluded one ...
LOSE_OCCLUDED = 0.03  # ... and P(seen -> missing) at least this
OCCLUSION_STRIDE = 5  # occlusion is evaluated every this many steps (0.5 s) and held in between
COAST_STEPS = 3  # misses up to this long are bridged with held positions; longer ones end the track
SWITCH_RATE = 0.002  # random id switches per seen step
SWITCH_STRIDE = 10**10  # the k-th id of body uid is uid + k * SWITCH_STRIDE (uids stay below this)

# positional noise (per axis): scale = NOISE_MEDIAN * lognormal(NOISE_LOG_SPREAD) * distance and speed factors
NOISE_MEDIAN = 0.1
NOISE_LOG_SPREAD = 0.6
NOISE_NEAR, NOISE_PER_M, NOISE_MAX_FACTOR = 0.45, 1.0 / 40.0, 2.0  # factor 0.45 + d / 40 m, at most 2
NOISE_PER_MPS, NOISE_MAX_SPEED = 0.025, 15.0  # factor 1 + 0.025 per m/s of mean speed (up to 15 m/s)
NOISE_FAST_RHO, NOISE_SLOW_RHO, NOISE_SLOW_SHARE = 0.2, 0.9, 0.2  # AR(1) mix; SLOW_SHARE of the variance
NOISE_ALONG, NOISE_ACROSS = 1.3, 0.5  # along / across the motion: per-axis RMS kept (sqrt((1.3^2 + 0.5^2) / 2) = 0.98)
AV_NOISE_PER_MPS = 0.0015  # m per m/s: the AV's localisation noise (fast AR(1) only; none standing still)
TIME_JITTER = 0.0037  # s, median per-scene std of a timestamp's offset from the grid (real: Δt std ~5 ms)
TIME_JITTER_SPREAD = 0.4  # lognormal spread of that std over scenes
TIME_JITTER_MAX = 0.03  # s, offsets are clipped to this (keeps timestamps strictly increasing)


def track_id(uid: int) -> str:
    """Argoverse-style track id string; uid 0 is the AV's all-zero id."""
    return f"00000000-0000-0000-0000-{uid:012d}"


def _ar1(eps: np.ndarray, rho: float) -> np.ndarray:
    """Unit-variance AR(1) along axis 1 of `eps` (white N(0, 1)), started stationary."""
    innovation = np.sqrt(1 - rho**2)
    # x_t = rho x_{t-1} + sqrt(1 - rho^2) eps_t, with x_0 = eps_0
    return lfilter([innovation], [1.0, -rho], eps, axis=1, zi=(1.0 - innovation) * eps[:, :1])[0]


_CORNERS = 0.5 * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * [VEHICLE_LENGTH, VEHICLE_WIDTH]


def occluded(
    rel: np.ndarray, heading: np.ndarray, present: np.ndarray, is_vehicle: np.ndarray, targets: np.ndarray
) -> np.ndarray:
    """Which targets are hidden behind a vehicle, as seen from the sensor at the origin.

    Args:
        rel: (S, M, 2) positions relative to the sensor; heading: (S, M); present: (S, M) bool;
        is_vehicle: (M,) bool (only vehicles occlude); targets: (K,) columns to test.

    Returns:
        (S, K) bool: the target's centre lies inside the bearing interval of a present vehicle's box (the
        bearings of its four corners) and the vehicle is nearer to the sensor than the target (the sensor's
        own vehicle should not be `present`). Intervals are clipped to +-90 degrees about the box's centre.
    """
    occ = np.flatnonzero(is_vehicle & present.any(0))
    if occ.shape[0] == 0 or targets.shape[0] == 0:
        return np.zeros((rel.shape[0], targets.shape[0]), bool)
    o_rel = rel[:, occ]  # (S, O, 2)
    c, s = np.cos(heading[:, occ])[..., None], np.sin(heading[:, occ])[..., None]
    dl, dw = _CORNERS[:, 0], _CORNERS[:, 1]
    cx = o_rel[..., :1] + dl * c - dw * s  # (S, O, 4) corners
    cy = o_rel[..., 1:] + dl * s + dw * c
    # tangents of the corners' bearings relative to the centre's bearing (corners behind the sensor: +-inf)
    along = o_rel[..., :1] * cx + o_rel[..., 1:] * cy
    across = o_rel[..., :1] * cy - o_rel[..., 1:] * cx
    tangent = np.where(along > 0, across / np.where(along > 0, along, 1.0), np.sign(across) * 1e9)
    lo, hi = np.minimum(tangent.min(-1), 0.0), np.maximum(tangent.max(-1), 0.0)
    o_dist = np.where(present[:, occ], np.sqrt((o_rel**2).sum(-1)), np.inf).astype(np.float32)
    t_rel = rel[:, targets].astype(np.float32)
    t_dist = np.sqrt((t_rel**2).sum(-1))
    # each target relative to each occluder's bearing: along (x) and across (y) it, in one product each;
    # lo * x <= y <= hi * x (lo <= 0 <= hi) also rules out targets behind the sensor (x < 0)
    o_axes = o_rel.astype(np.float32).transpose(0, 2, 1)  # (S, 2, O)
    x = t_rel @ o_axes  # (S, K, O)
    y = t_rel @ np.stack([-o_axes[:, 1], o_axes[:, 0]], axis=1)
    cover = (y >= lo.astype(np.float32)[:, None] * x) & (y <= hi.astype(np.float32)[:, None] * x)
    cover &= o_dist[:, None] < t_dist[:, :, None]
    return cover.any(2)


class _TrackerSensor:
    """Detection, coasting, track identities, velocities and noise of `windows.SceneCutter` (it draws from the
    cutter's `rng` and reads its `noise`). Shapes: T steps, M body columns, K tracks."""

    def _detect(
        self,
        rel: np.ndarray,
        dist: np.ndarray,
        heading: np.ndarray,
        is_vehicle: np.ndarray,
        uid: np.ndarray,
        in_range: np.ndarray,
        av_col: int,
        focal_col: int,
    ) -> np.ndarray:
        """(T, M) bool state of each column's seen / missing Markov chain (the AV's column always seen):
        transition rates from the distance to the AV and from occlusion (a new body in a slot starts from
        the stationary share)."""
        T, M = dist.shape
        others = np.ones(M, bool)
        others[av_col] = False
        targets = np.flatnonzero(others & in_range.any(0))
        sample = np.arange(0, T, OCCLUSION_STRIDE)
        present = in_range[sample]
        present[:, av_col] = False
        hidden = np.zeros((T, M), bool)
        hidden[:, targets] = np.repeat(
            occluded(rel[sample], heading[sample], present, is_vehicle, targets), OCCLUSION_STRIDE, axis=0
        )[:T]
        ramp = np.clip((dist - DETECT_FULL_M) / (SENSOR_RANGE - DETECT_FULL_M), 0.0, 1.0)
        p = (DETECT_NEAR - (DETECT_NEAR - DETECT_AT_RANGE) * ramp) * np.where(hidden, OCCLUDED_DETECT, 1.0)
        lose = LOSE_NEAR + (LOSE_FAR - LOSE_NEAR) * ramp
        lose = np.where(hidden, np.maximum(lose, LOSE_OCCLUDED), lose)
        recover = np.minimum(lose * p / (1.0 - p), 1.0)
        p = recover / (recover + lose)  # the stationary seen share (changed where recover was capped)
        u = self.rng.random((T, M))
        # state_t = state_{t-1} ? u_t >= lose_t : u_t < recover_t, solved without a loop over steps: a step
        # sets the state whatever it was (to seen if lose <= u < recover, to missing if recover <= u < lose),
        # flips it (u < both) or keeps it (u >= both); the first step and a new body in the slot set it from
        # the stationary share.
        fresh = np.ones((T, M), bool)
        fresh[1:] = uid[1:] != uid[:-1]
        flip = (u < np.minimum(lose, recover)) & ~fresh
        to_seen = np.where(fresh, u < p, (u >= lose) & (u < recover))
        setting = fresh | to_seen | ((u >= recover) & (u < lose))
        last_set = np.maximum.accumulate(np.where(setting, np.arange(T)[:, None], 0), axis=0)
        flips = np.cumsum(flip, axis=0)
        col = np.arange(M)[None]
        state = to_seen[last_set, col] ^ ((flips - flips[last_set, col]) % 2 == 1)
        state[:, av_col] = True
        return state

    @staticmethod
    def _coast(seen: np.ndarray, uid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bridge misses of up to COAST_STEPS steps between two detections of the same body: (valid, held)
        (T, M) bool, held where the reported position repeats the last detection."""
        T, M = seen.shape
        step = np.arange(T)[:, None]
        last = np.maximum.accumulate(np.where(seen, step, -(10**6)), axis=0)  # last seen step <= t
        prev = np.full((T, M), -(10**6))
        prev[1:] = last[:-1]
        gap = step - prev - 1  # misses just before each step
        same = np.take_along_axis(uid, np.maximum(prev, 0), axis=0) == uid
        bridge = seen & (gap >= 1) & (gap <= COAST_STEPS) & same  # the detection that ends a short miss
        held = np.zeros((T, M), bool)
        for k in range(1, COAST_STEPS + 1):
            held[:-k] |= bridge[k:] & (gap[k:] >= k)
        return seen | held, held

    def _identities(
        self, valid: np.ndarray, held: np.ndarray, uid: np.ndarray, av_col: int, focal_col: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Split each column's valid steps into tracks: a new track at a new body, after a gap (a miss the
        tracker did not bridge), or at random (SWITCH_RATE per detected step); the AV and focal agent keep
        one track each.

        Returns:
            track_first (K,) first step (-2 AV, -1 AGENT), track_of (T, M) track of each valid (step, column)
            (garbage elsewhere), ids (K,) id numbers (0 for the AV); tracks in column-major order.
        """
        T, M = valid.shape
        switch = self.rng.random((T, M)) < SWITCH_RATE
        new = np.zeros((T, M), bool)
        new[0] = valid[0]
        new[1:] = valid[1:] & (~valid[:-1] | (uid[1:] != uid[:-1]) | (switch[1:] & ~held[1:]))
        new[:, [av_col, focal_col]] = False
        new[0, [av_col, focal_col]] = True
        first_row = np.concatenate([[0], np.cumsum(new.sum(0))[:-1]])
        track_of = first_row[None] + np.cumsum(new, axis=0) - 1
        c_new, t_new = np.nonzero(new.T)  # column-major, as track_of counts: a column's tracks in time order
        track_first = t_new.copy()
        body = uid[t_new, c_new]
        # k-th track of a body (its tracks are consecutive, in time order) gets id uid + k * SWITCH_STRIDE
        starts_body = np.ones(body.shape[0], bool)
        starts_body[1:] = body[1:] != body[:-1]
        k = np.arange(body.shape[0]) - np.maximum.accumulate(
            np.where(starts_body, np.arange(body.shape[0]), 0)
        )
        if body.max(initial=0) >= SWITCH_STRIDE or k.max(initial=0) >= 100:
            raise ValueError("track uids too large for switched track ids")
        ids = body + k * SWITCH_STRIDE
        ids[first_row[av_col]] = 0
        track_first[first_row[av_col]], track_first[first_row[focal_col]] = -2, -1
        return track_first, track_of, ids

    @staticmethod
    def _velocity(pos: np.ndarray, uid: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """(T, M, 2) velocity (m/s) of each column at each step: the next step's motion when the sample is
        late (offset >= 0), the previous one's when early, the other one where a body enters or leaves."""
        step = np.diff(pos, axis=0) / DT  # (T-1, M, 2): motion from t to t+1
        ok = (uid[1:] == uid[:-1]) & (uid[1:] >= 0)
        fwd = np.zeros_like(pos)
        bwd = np.zeros_like(pos)
        fwd_ok = np.zeros(uid.shape, bool)
        bwd_ok = np.zeros(uid.shape, bool)
        fwd[:-1], fwd_ok[:-1] = step, ok
        bwd[1:], bwd_ok[1:] = step, ok
        late = (offset >= 0)[:, None]
        first = np.where(late, fwd_ok, bwd_ok)[..., None]
        other = np.where(late, bwd_ok, fwd_ok)[..., None]
        late = late[..., None]
        chosen = np.where(late, fwd, bwd)
        fallback = np.where(late, bwd, fwd)
        return np.where(first, chosen, np.where(other, fallback, 0.0))

    def _noisy(
        self, positions: np.ndarray, valid: np.ndarray, held: np.ndarray, dist: np.ndarray
    ) -> np.ndarray:
        """Tracker noise on every track (row 0 is the AV): a lognormal per-track scale times distance and
        speed factors (the same for AGENT and OTHERS; AV_NOISE_PER_MPS x speed for the AV) on a fast + slow
        AR(1) mix; held steps repeat the last detection. Draws the same random numbers with `noise` off, then
        returns the positions unchanged."""
        rng = self.rng
        n, T = valid.shape
        mean_dist = (dist * valid).sum(1) / np.maximum(valid.sum(1), 1)
        both = valid[:, 1:] & valid[:, :-1]
        moved = np.sqrt((np.diff(positions, axis=1) ** 2).sum(-1)) * both
        speed = moved.sum(1) / (np.maximum(both.sum(1), 1) * DT)
        factor = np.minimum(NOISE_NEAR + NOISE_PER_M * mean_dist, NOISE_MAX_FACTOR)
        factor *= 1.0 + NOISE_PER_MPS * np.minimum(speed, NOISE_MAX_SPEED)
        sigma = NOISE_MEDIAN * np.exp(NOISE_LOG_SPREAD * rng.normal(size=n)) * factor
        sigma[0] = AV_NOISE_PER_MPS * speed[0]
        eps = rng.normal(size=(2, n, T, 2))
        if not self.noise:
            return positions
        slow_share = np.full(n, NOISE_SLOW_SHARE)
        slow_share[0] = 0.0
        fast, slow = _ar1(eps[0], NOISE_FAST_RHO), _ar1(eps[1], NOISE_SLOW_RHO)
        mix = np.sqrt(1 - slow_share)[:, None, None] * fast + np.sqrt(slow_share)[:, None, None] * slow
        # a tracker's box centre wanders more along the object than across it: mix holds (along, across)
        steps = np.arange(T)[None]  # invalid steps take the nearest valid position, so fragment ends are one-sided
        last = np.maximum.accumulate(np.where(valid, steps, -1), axis=1)
        nxt = np.flip(np.minimum.accumulate(np.flip(np.where(valid, steps, T), axis=1), axis=1), axis=1)
        fill = np.where(last >= 0, last, np.minimum(nxt, T - 1))
        motion = np.gradient(np.take_along_axis(positions, fill[..., None], axis=1), axis=1)
        norm = np.sqrt((motion**2).sum(-1, keepdims=True))
        along = np.where(norm > 1e-3, motion / np.maximum(norm, 1e-9), np.array([1.0, 0.0]))
        across = np.stack([-along[..., 1], along[..., 0]], axis=-1)
        mix = NOISE_ALONG * mix[..., :1] * along + NOISE_ACROSS * mix[..., 1:] * across
        out = positions + mix * sigma[:, None, None]
        source = np.maximum.accumulate(np.where(held, 0, np.arange(T)[None]), axis=1)  # the last detection
        return np.take_along_axis(out, source[..., None], axis=1)
