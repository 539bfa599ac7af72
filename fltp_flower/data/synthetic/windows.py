"""Cut 5 s scenes out of a recorded simulation: pick focal windows, an AV, and what its tracker would report.

A candidate window is (start step, vehicle slot) where the slot holds one vehicle, on a lane, for all 50
steps. Windows are drawn per category (left turn, right turn, straight through a junction, other) so a share
of scenes turn or cross junctions; each focal vehicle is used once, and a focal vehicle that (nearly) stands
still is kept only rarely (in about STATIONARY_SHARE of a cut's scenes). The AV is a vehicle on a lane (not
parked) near the focal agent, moving when one is.

Before anything random is drawn for it, a scene's ground truth (every body in sensor range at every step)
is checked for overlapping bodies (`bodies.overlapping_pairs`; pairs of two pedestrians, who walk past each
other in the simulation, do not count) and the scene is dropped if any overlap (`rejected_overlap`).

The sensor model, applied to ground truth, imitates a tracker on the AV:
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

from fltp_flower.data.argoverse_v1 import VectorMap
from fltp_flower.data.scene import NUM_STEPS, LaneMap, Scene
from fltp_flower.data.synthetic.bodies import overlapping_pairs
from fltp_flower.data.synthetic.network import TURN_LEFT, TURN_RIGHT, RoadNetwork
from fltp_flower.data.synthetic.traffic import DT, VEHICLE_LENGTH, VEHICLE_WIDTH, SimRecord

CATEGORIES = ("left", "right", "junction", "other")
AV_RADIUS = 35.0  # m, how far from the focal agent (at step 19) the AV may be (real AGENT-AV median ~24 m)
AV_MIN_SPEED = 1.0  # m/s mean speed over the window: a moving AV is preferred
SENSOR_RANGE = 100.0  # m around the AV
FOCAL_RANGE = 30.0  # m around the focal agent (also tracked)
STATIONARY_SPEED = 1.0  # m/s: a focal agent slower than this on average over the window stands still ...
STATIONARY_SHARE = 0.03  # ... and at most about this share of a cut's scenes have one
STOP_SPEED = 1.0  # m/s over the last observed or the last future second: the focal vehicle stops or waits ...
KEEP_STOPPING = 0.3  # ... and such a window is kept with this probability (Argoverse mines moving agents)
REJECT_PEDESTRIAN_PAIRS = False  # walkers pass each other in the simulation: only pairs with a vehicle reject
EPOCH = 315_970_000.0  # s, an Argoverse-like timestamp offset
POSITION_DECIMALS = 4  # positions are rounded to 0.1 mm (far below the noise), keeping the CSVs compact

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


def candidate_windows(
    record: SimRecord, net: RoadNetwork, num_vehicles: int, stride: int = 5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Windows whose focal slot holds one vehicle for all 50 steps, on a lane mid-window (not parked).

    Returns:
        starts (C,) int start steps, slots (C,) int vehicle slots, category (C,) int index into CATEGORIES.
    """
    uid = record.uid[:, :num_vehicles]
    last = uid.shape[0] - NUM_STEPS
    if last < 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    starts = np.arange(0, last + 1, stride)
    full = (uid[starts] >= 0) & (uid[starts + NUM_STEPS - 1] == uid[starts])  # uids are never reused
    full &= np.asarray(record.is_vehicle[:num_vehicles], bool)[None]
    st, sl = np.nonzero(full)
    st = starts[st]
    middle = record.lane[st[:, None] + np.arange(15, 40)[None], sl[:, None]]  # (C, 25) lanes mid-window
    on_lane = (middle >= 0).all(1)
    st, sl, middle = st[on_lane], sl[on_lane], middle[on_lane]
    turn = net.lanes.turn_direction[middle]
    inter = net.lanes.is_intersection[middle]
    category = np.where(
        (turn == TURN_LEFT).any(1), 0, np.where((turn == TURN_RIGHT).any(1), 1, np.where(inter.any(1), 2, 3))
    )
    return st.astype(np.int64), sl.astype(np.int64), category.astype(np.int64)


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


class SceneCutter:
    """Assembles scenes from one `SimRecord`; `num_vehicles` slots are vehicles, the rest pedestrians.

    `vector_map` (the city's lanes as a `VectorMap`) selects `Scene.lanes` exactly as `read_sequence_csv`
    does with the same `lane_margin`; with `with_lanes` False scenes get no lanes (for writing CSVs only).
    With `noise` False positions are ground truth and timestamps on the 10 Hz grid, the rest as with noise.

    Attributes:
        rejected_overlap: windows dropped so far because two bodies overlap in their ground truth.
        rejected_stationary: windows passed over so far because their focal agent stands still (and the cut
            had its share of such scenes already).
    """

    def __init__(
        self,
        net: RoadNetwork,
        vector_map: VectorMap,
        record: SimRecord,
        num_vehicles: int,
        rng: np.random.Generator,
        time_offset: float,
        lane_margin: float = 100.0,
        with_lanes: bool = True,
        noise: bool = True,
    ) -> None:
        self.net, self.vector_map, self.record, self.num_vehicles = net, vector_map, record, num_vehicles
        self.rng, self.time_offset, self.lane_margin = rng, time_offset, lane_margin
        self.with_lanes, self.noise = with_lanes, noise
        self.rejected_overlap = 0
        self.rejected_stationary = 0

    def cut(
        self, n: int, mix: tuple[float, float, float, float], used: set[int], seq_ids: list[int]
    ) -> list[Scene]:
        """Up to n scenes (fewer if the record runs out), drawing categories by `mix`; `used` focal uids
        are skipped and extended. `seq_ids` gives the ids of the scenes in order."""
        starts, slots, category = candidate_windows(self.record, self.net, self.num_vehicles)
        focal_uid = self.record.uid[starts, slots] if starts.shape[0] else np.zeros(0, np.int64)
        order = self.rng.permutation(starts.shape[0])
        pools = [list(order[category[order] == c]) for c in range(len(CATEGORIES))]
        wanted = self.rng.choice(len(CATEGORIES), size=4 * n + 16, p=np.asarray(mix) / np.sum(mix))
        scenes: list[Scene] = []
        draws = iter(wanted)
        stationary_quota = int(STATIONARY_SHARE * n + self.rng.random())  # stochastic rounding
        while len(scenes) < n and any(pools):
            c = next(draws, None)
            if c is None or not pools[c]:
                c = next(k for k in (3, 2, 1, 0) if pools[k])
            idx = pools[c].pop()
            uid = int(focal_uid[idx])
            if uid in used:
                continue
            start, slot = int(starts[idx]), int(slots[idx])
            still = self._stands_still(start, slot)
            if still and stationary_quota <= 0:
                self.rejected_stationary += 1
                continue
            if not still and self._stops(start, slot) and self.rng.random() >= KEEP_STOPPING:
                self.rejected_stationary += 1
                continue
            scene = self._scene(start, slot, str(seq_ids[len(scenes)]))
            if scene is not None:
                used.add(uid)
                scenes.append(scene)
                stationary_quota -= still
        return scenes

    def _stops(self, start: int, slot: int) -> bool:
        """The focal vehicle is (nearly) standing at the end of the history or of the future (1 s means)."""
        track = self.record.positions[start : start + NUM_STEPS, slot]
        speed = np.sqrt((np.diff(track, axis=0) ** 2).sum(1)) / DT
        return bool(speed[9:19].mean() < STOP_SPEED or speed[-10:].mean() < STOP_SPEED)

    def _stands_still(self, start: int, slot: int) -> bool:
        track = self.record.positions[start : start + NUM_STEPS, slot]
        path = float(np.sqrt((np.diff(track, axis=0) ** 2).sum(1)).sum())
        return path < STATIONARY_SPEED * (NUM_STEPS - 1) * DT

    def _scene(self, start: int, focal_slot: int, seq_id: str) -> Scene | None:
        rec, rng, nv, T = self.record, self.rng, self.num_vehicles, NUM_STEPS
        window = slice(start, start + T)
        uid_all = rec.uid[window]
        # the AV: a vehicle (not parked: on a lane all along) within AV_RADIUS of the focal agent, moving if any
        full = (uid_all[0, :nv] >= 0) & (uid_all[-1, :nv] == uid_all[0, :nv])
        full &= np.asarray(rec.is_vehicle[:nv], bool)
        full[focal_slot] = False
        focal_xy = rec.positions[start + 19, focal_slot]
        near = ((rec.positions[start + 19, :nv] - focal_xy) ** 2).sum(1) < AV_RADIUS**2
        av_choices = np.flatnonzero(full & near)
        av_choices = av_choices[(rec.lane[window, av_choices] >= 0).all(0)]
        if av_choices.shape[0] == 0:
            return None
        av_tracks = rec.positions[window, av_choices]
        av_speed = np.sqrt((np.diff(av_tracks, axis=0) ** 2).sum(-1)).sum(0) / ((T - 1) * DT)
        moving = av_choices[av_speed > AV_MIN_SPEED]
        av_slot = int(rng.choice(moving if moving.shape[0] else av_choices))

        # coarse pass every 7th step with a margin for motion in between, then the exact test on those
        coarse = rec.positions[start : start + T : 7]
        reach = SENSOR_RANGE + 25.0
        dx, dy = (coarse[..., k] - coarse[:, av_slot : av_slot + 1, k] for k in (0, 1))
        close = dx * dx + dy * dy < reach**2  # (8, A): the same sums as ((d ** 2).sum(-1))
        close[:, [av_slot, focal_slot]] = True
        agents = np.flatnonzero(close.any(0) & (rec.uid[start : start + T : 7] >= 0).any(0))
        av_col, focal_col = int(np.searchsorted(agents, av_slot)), int(np.searchsorted(agents, focal_slot))
        pos = rec.positions[window, agents]  # (T, M, 2) ground truth
        uid = uid_all[:, agents]
        heading = rec.heading[window, agents]
        is_vehicle = np.asarray(rec.is_vehicle[agents], bool)
        rel = pos - pos[:, av_col : av_col + 1]
        dist = np.sqrt((rel**2).sum(-1))  # (T, M) to the AV
        focal_dist2 = ((pos - pos[:, focal_col : focal_col + 1]) ** 2).sum(-1)
        in_range = (uid >= 0) & ((dist < SENSOR_RANGE) | (focal_dist2 < FOCAL_RANGE**2))
        keep = np.flatnonzero(in_range.any(0))  # columns in range at some step (AV and focal among them)
        av_col, focal_col = int(np.searchsorted(keep, av_col)), int(np.searchsorted(keep, focal_col))
        pos, uid, heading, is_vehicle = pos[:, keep], uid[:, keep], heading[:, keep], is_vehicle[keep]
        rel, dist, in_range = rel[:, keep], dist[:, keep], in_range[:, keep]
        pairs = overlapping_pairs(pos, heading, is_vehicle, in_range)
        if not REJECT_PEDESTRIAN_PAIRS:
            pairs = pairs[is_vehicle[pairs[:, 1]] | is_vehicle[pairs[:, 2]]]
        if pairs.shape[0]:
            self.rejected_overlap += 1
            return None

        chain = self._detect(rel, dist, heading, is_vehicle, uid, in_range, av_col, focal_col)
        valid_cm, held_cm = self._coast(chain & in_range, uid)
        valid_cm[:, [av_col, focal_col]] = True  # the focal agent's longer misses: reported all the same
        track_first, track_of, ids = self._identities(valid_cm, held_cm, uid, av_col, focal_col)
        n_tracks = ids.shape[0]

        # sampling times off the 10 Hz grid; ground truth at those times (linear in the step's motion)
        nominal = EPOCH + self.time_offset + rec.start_time + (start + np.arange(T)) * DT
        scale = TIME_JITTER * np.exp(TIME_JITTER_SPREAD * rng.normal())
        offset = np.clip(rng.normal(0.0, scale, T), -TIME_JITTER_MAX, TIME_JITTER_MAX)
        if self.noise:
            stamps = np.round(nominal + offset, 3)
            pos = pos + (stamps - nominal)[:, None, None] * self._velocity(pos, uid, stamps - nominal)
        else:
            stamps = np.round(nominal, 3)

        rank = np.lexsort((ids, track_first))  # AV then AGENT (first = -2, -1), the rest by first appearance
        row_of = np.empty(n_tracks, np.int64)
        row_of[rank] = np.arange(n_tracks)
        ids = ids[rank]
        steps, cols = np.nonzero(valid_cm)
        rows = row_of[track_of[steps, cols]]
        positions = np.zeros((n_tracks, T, 2))
        valid = np.zeros((n_tracks, T), bool)
        held = np.zeros((n_tracks, T), bool)
        track_dist = np.zeros((n_tracks, T))
        positions[rows, steps] = pos[steps, cols]
        valid[rows, steps] = True
        held[rows, steps] = held_cm[steps, cols]
        track_dist[rows, steps] = dist[steps, cols]
        positions = self._noisy(positions, valid, held, track_dist)
        types = np.full(n_tracks, "OTHERS", dtype=object)
        types[0], types[1] = "AV", "AGENT"
        positions = np.where(valid[..., None], np.round(positions, POSITION_DECIMALS), 0.0)
        lanes = (
            self.vector_map.lanes.subset(self.vector_map.lanes_near(positions[valid], self.lane_margin))
            if self.with_lanes
            else LaneMap.empty()
        )
        return Scene(
            seq_id=seq_id,
            city=self.net.city,
            timestamps=stamps,
            track_ids=np.array([track_id(int(u)) for u in ids]),
            object_types=types.astype(str),
            positions=positions,
            valid=valid,
            agent_index=1,
            av_index=0,
            lanes=lanes,
        )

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
