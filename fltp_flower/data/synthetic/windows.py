"""Cut 5 s scenes out of a recorded simulation: pick focal windows, an AV, and what its tracker would report.

A candidate window is (start step, vehicle slot) where the slot holds one vehicle, on a lane, for all 50
steps. Windows are drawn per category (left turn, right turn, straight through a junction, other) so a share
of scenes turn or cross junctions; each focal vehicle is used once, and a focal vehicle that (nearly) stands
still is kept only rarely (in about STATIONARY_SHARE of a cut's scenes). The AV is a vehicle on a lane (not
parked) near the focal agent, moving when one is.

Before anything random is drawn for it, a scene's ground truth (every body in sensor range at every step)
is checked for overlapping bodies (`bodies.overlapping_pairs`; pairs of two pedestrians, who walk past each
other in the simulation, do not count) and the scene is dropped if any overlap (`rejected_overlap`).

The sensor model applied to each scene's ground truth (detection, coasting, id switches, noise, timestamps):
`sensor`.
"""

from __future__ import annotations

import numpy as np

from fltp_flower.data.argoverse_v1 import VectorMap
from fltp_flower.data.scene import NUM_STEPS, LaneMap, Scene
from fltp_flower.data.synthetic.bodies import overlapping_pairs
from fltp_flower.data.synthetic.network import TURN_LEFT, TURN_RIGHT, RoadNetwork
from fltp_flower.data.synthetic.sensor import (
    FOCAL_RANGE,
    SENSOR_RANGE,
    TIME_JITTER,
    TIME_JITTER_MAX,
    TIME_JITTER_SPREAD,
    _TrackerSensor,
    track_id,
)
from fltp_flower.data.synthetic.traffic import DT, SimRecord

CATEGORIES = ("left", "right", "junction", "other")
AV_RADIUS = 35.0  # m, how far from the focal agent (at step 19) the AV may be (real AGENT-AV median ~24 m)
AV_MIN_SPEED = 1.0  # m/s mean speed over the window: a moving AV is preferred
STATIONARY_SPEED = 1.0  # m/s: a focal agent slower than this on average over the window stands still ...
STATIONARY_SHARE = 0.03  # ... and at most about this share of a cut's scenes have one
STOP_SPEED = 1.0  # m/s over the last observed or the last future second: the focal vehicle stops or waits ...
KEEP_STOPPING = 0.3  # ... and such a window is kept with this probability (Argoverse mines moving agents)
REJECT_PEDESTRIAN_PAIRS = False  # walkers pass each other in the simulation: only pairs with a vehicle reject
EPOCH = 315_970_000.0  # s, an Argoverse-like timestamp offset
POSITION_DECIMALS = 4  # positions are rounded to 0.1 mm (far below the noise), keeping the CSVs compact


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


class SceneCutter(_TrackerSensor):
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
