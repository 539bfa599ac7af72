"""Vectorised traffic simulation on a `RoadNetwork`: IDM car-following, signals, stop signs, give-way at
conflict zones with gap acceptance, yielding to pedestrians on crosswalks, smooth lane changes, parked
vehicles that pull out and vehicles that pull in, per-driver lateral offsets and corner cutting.

One `simulate` call runs a whole city for warm-up + recording time; every per-step operation is a numpy
array operation over all vehicle slots (no per-vehicle Python loop). A vehicle that leaves the city frees
its slot; a newly entering vehicle gets a new, never reused track uid.

No two bodies ever overlap: after every step the new vehicle boxes and pedestrian discs are checked
(`bodies.overlapping`), and every body that would overlap another is put back where it was, standing
(`_Traffic.step`), until none does. The yielding rules make such holds rare; they are the guarantee.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fltp_flower.data.synthetic.bodies import PEDESTRIAN_RADIUS, VEHICLE_LENGTH, VEHICLE_WIDTH, overlapping
from fltp_flower.data.synthetic.cities import CityStyle
from fltp_flower.data.synthetic.conflicts import conflicts_of
from fltp_flower.data.synthetic.network import TURN_LEFT, TURN_RIGHT, RoadNetwork
from fltp_flower.data.synthetic.pedestrians import Pedestrians

__all__ = ["DT", "PEDESTRIAN_RADIUS", "VEHICLE_LENGTH", "VEHICLE_WIDTH", "SimConfig", "SimRecord", "simulate"]

DT = 0.1  # s, Argoverse's 10 Hz
MIN_GAP = 2.0  # IDM s0, m
AMBER = 4.0  # s of amber + all-red at the end of each green phase
STOP_WAIT = 1.5  # s a vehicle stands at a stop sign before it goes
LANE_CHANGE_EVERY = 4  # steps between lane-change decisions (the attempt rate is scaled to match)
ZONE_MARGIN = 0.8  # m kept clear before a conflict zone or crosswalk
KERB_OFFSET = 2.85  # m from the outer lane's centre to a parked car's centre (lane_width / 2 + 1.1)
PARK_RATE = 0.004  # per vehicle-second: a moving vehicle next to a free kerb slot decides to pull in
PULL_OUT_RATE = 1.0 / 400.0  # per parked-vehicle-second
PULL_OUT_S, PULL_OUT_SPEED = 2.5, 2.5  # a pull-out steers into the lane in this many s, creeping at most this fast
PULL_IN_M = 5.0  # a pull-in steers to the kerb over its last this many m
DEADLOCK_S = 20.0  # blocked this long: give-way rules are waived (zone occupancy still holds)
STUCK_S = 90.0  # standing this long without moving at all: the vehicle leaves the simulation
_KEY = 1.0e5  # sort key = lane * _KEY + s (lanes are shorter than this)
HALF = VEHICLE_LENGTH / 2


@dataclass(frozen=True)
class SimConfig:
    """One simulation run. `density` in vehicles per lane-km at start, `inflow` vehicles/s per entry lane,
    `parked_share` of the kerb slots holding a parked car at start."""

    warmup_s: float
    record_s: float
    max_vehicles: int
    density: float
    inflow: float
    inflow_period_s: float = 90.0
    parked_share: float = 0.5


@dataclass(frozen=True)
class SimRecord:
    """Recorded steps. S steps, A = V vehicle slots + Q pedestrians.

    Attributes:
        positions: (S, A, 2) float64 city-frame xy (0 where inactive).
        uid: (S, A) int64 track uid, -1 where the slot is inactive. Uids are never reused.
        lane: (S, A) int32 lane row of a vehicle, -1 for pedestrians, parked vehicles and inactive slots.
        heading: (S, A) float64 heading (rad) of each body (vehicles' boxes are VEHICLE_LENGTH x VEHICLE_WIDTH
            around `positions`), 0 where inactive.
        is_vehicle: (A,) bool, the slot holds vehicles (moving or parked); False for pedestrians.
        start_time: simulation time (s) of the first recorded step.
    """

    positions: np.ndarray
    uid: np.ndarray
    lane: np.ndarray
    heading: np.ndarray
    is_vehicle: np.ndarray
    start_time: float

    @property
    def num_vehicles(self) -> int:
        """Vehicle slots (they come first; pedestrians after)."""
        return int(np.asarray(self.is_vehicle).sum())


def _density_field(net: RoadNetwork, rng: np.random.Generator, xy: np.ndarray) -> np.ndarray:
    """(M,) positive spatial density multiplier at points xy (M, 2): a few random hot spots."""
    lo, hi = net.points.reshape(-1, 2).min(0), net.points.reshape(-1, 2).max(0)
    centres = rng.uniform(lo, hi, size=(3, 2))
    amp = rng.uniform(0.5, 2.0, size=3)
    sigma = 0.2 * float(np.max(hi - lo))
    d2 = ((xy[:, None, :] - centres[None]) ** 2).sum(-1)
    field = np.exp((amp * np.exp(-d2 / (2 * sigma**2))).sum(1))
    return field / field.mean()


def _smooth(t: np.ndarray) -> np.ndarray:
    """Cosine ease from 1 (t <= 0) to 0 (t >= 1): a lateral profile without kinks."""
    return 0.5 * (1.0 + np.cos(np.pi * np.clip(t, 0.0, 1.0)))


def _csr(rows_of_lane: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(flat rows, start, count) of a -1 padded (L, C) row table: lane l's rows are flat[start[l]:][:count[l]]."""
    present = rows_of_lane >= 0
    count = present.sum(1)
    return rows_of_lane[present], np.cumsum(count) - count, count


class UnresolvedOverlap(RuntimeError):
    """The no-overlap guarantee met an overlap that putting bodies back cannot remove (a simulator bug)."""


class _Traffic:
    """Mutable simulation state; arrays of length V (vehicle slots)."""

    _STATE = (
        "active", "parked", "uid", "lane", "s", "speed", "shift0", "lc_t", "lc_T", "next1", "next2",
        "wait", "cooldown", "heading", "kerb", "park_slot", "hesitate", "blocked_s", "still_s",
        "was_blocked", "bias", "cut", "factor", "headway", "critical_gap",
    )  # fmt: skip  (everything a put-back restores, driver traits included: a freed slot may be refilled)

    def __init__(self, net: RoadNetwork, style: CityStyle, cfg: SimConfig, rng: np.random.Generator) -> None:
        self.net, self.style, self.cfg, self.rng = net, style, cfg, rng
        self.table = conflicts_of(net)
        self._points_x, self._points_y = (np.ascontiguousarray(net.points[..., k]).reshape(-1) for k in (0, 1))
        self._zone_rows, self._walk_rows = _csr(self.table.rows_of_lane), _csr(self.table.walk_rows_of_lane)
        self._zone_line = self.table.enter - HALF - ZONE_MARGIN  # (R,) where a vehicle stops for a zone
        self._walk_line = self.table.walk_enter - HALF - ZONE_MARGIN  # (X,) ... for a crosswalk
        n_l = net.num_lanes
        self.length = np.append(net.length, np.inf)  # index -1 (no lane) -> sentinel
        self.limit = np.append(net.speed_limit, np.inf)
        self.signal = np.append(net.signal_node, -1)
        self.phase = np.append(net.signal_phase, 0)
        self.stop = np.append(net.stop_controlled, False)
        turn = net.lanes.turn_direction
        self.is_junction = net.lanes.is_intersection
        self.is_left = turn == TURN_LEFT
        self.turn_sign = np.append(np.where(turn == TURN_LEFT, 1.0, np.where(turn == TURN_RIGHT, -1.0, 0.0)), 0.0)
        self.signal_offset = net.signal_offset + rng.uniform(0, net.signal_cycle)
        self.parked_at_start = np.flatnonzero(rng.random(net.kerb_slots.shape[0]) < cfg.parked_share)
        v = self.slots = cfg.max_vehicles + self.parked_at_start.shape[0]  # moving vehicles + parked cars
        self.active = np.zeros(v, bool)
        self.parked = np.zeros(v, bool)
        self.uid = np.full(v, -1, np.int64)
        self.lane = np.full(v, n_l, np.int64)
        self.s = np.zeros(v)
        self.speed = np.zeros(v)
        self.shift0 = np.zeros(v)  # lateral offset (m, left +) at the start of a lane change / pull-out
        self.lc_t = np.zeros(v)  # s since that start
        self.lc_T = np.ones(v)  # its duration (s)
        self.bias = np.zeros(v)  # the driver's own lateral offset in the lane (m)
        self.cut = np.zeros(v)  # corner cutting (m toward the inside of a turn at its middle)
        self.next1 = np.full(v, -1, np.int64)
        self.next2 = np.full(v, -1, np.int64)
        self.factor = np.ones(v)
        self.headway = np.ones(v)
        self.critical_gap = np.full(v, 4.0)
        self.wait = np.zeros(v)
        self.cooldown = np.zeros(v)
        self.heading = np.zeros(v)
        self.kerb = np.full(v, -1, np.int64)  # kerb slot a parked vehicle stands in
        self.park_slot = np.full(v, -1, np.int64)  # kerb slot a vehicle is pulling into
        self.hesitate = np.zeros(v)
        self.blocked_s = np.zeros(v)
        self.still_s = np.zeros(v)
        self.was_blocked = np.zeros(v, bool)
        self.slot_taken = np.zeros(net.kerb_slots.shape[0] + 1, bool)  # last entry: 'no slot' (-1)
        self.kerb_s = np.append(net.kerb_s, np.inf)  # index -1 (no slot) -> inf
        self.next_uid = 1
        self.time = 0.0
        self.step_count = 0
        self.holds = 0  # bodies put back by the overlap guarantee (diagnostic)
        entry_xy = net.points[net.entry_rows, 0]
        self.entry_rate = cfg.inflow * _density_field(net, rng, entry_xy)
        self.entry_phase = rng.uniform(0, 2 * np.pi, len(net.entry_rows))
        self._populate()

    # --- helpers ----------------------------------------------------------------------------------
    def _choose(self, rows: np.ndarray) -> np.ndarray:
        """A random successor row of each lane in `rows` (-1 stays -1, and a lane without successors -> -1)."""
        u = self.rng.random(rows.shape[0])
        safe = np.where(rows >= 0, rows, 0)
        idx = (u[:, None] > self.net.successor_cumprob[safe]).sum(1)
        nxt = self.net.successor_rows[safe, np.minimum(idx, self.net.successor_rows.shape[1] - 1)]
        return np.where(rows >= 0, nxt, -1)

    def _new_drivers(self, slots: np.ndarray) -> None:
        n, rng, style = slots.shape[0], self.rng, self.style
        self.factor[slots] = rng.uniform(*style.speed_factor, n)
        self.headway[slots] = rng.uniform(*style.headway, n)
        self.critical_gap[slots] = rng.uniform(3.0, 6.0, n)
        self.bias[slots] = np.clip(rng.normal(0.0, 0.25, n), -0.5, 0.5)
        self.cut[slots] = rng.uniform(0.0, 0.9, n)
        self.uid[slots] = self.next_uid + np.arange(n)
        self.next_uid += n
        self.active[slots] = True
        self.parked[slots] = False
        self.kerb[slots] = -1
        self.park_slot[slots] = -1
        self.shift0[slots] = 0.0
        self.lc_t[slots], self.lc_T[slots] = 0.0, 1.0
        for name in ("wait", "cooldown", "hesitate", "blocked_s", "still_s"):
            getattr(self, name)[slots] = 0.0
        self.was_blocked[slots] = False
        self.next1[slots] = self._choose(self.lane[slots])
        self.next2[slots] = self._choose(self.next1[slots])

    def _populate(self) -> None:
        """Initial vehicles: Poisson per lane from the density field, spaced >= 8 m on a lane, then parked
        cars in a share of the kerb slots; any that would overlap another body is left out."""
        net, rng, cap = self.net, self.rng, self.cfg.max_vehicles
        mid = net.points[:, net.points.shape[1] // 2]
        mean = self.cfg.density * net.length / 1000.0 * _density_field(net, rng, mid)
        mean = np.where(net.lanes.is_intersection, 0.0, mean)  # nobody starts inside a junction
        lanes = np.repeat(np.arange(net.num_lanes), rng.poisson(mean))
        s = rng.uniform(0, net.length[lanes])
        order = np.lexsort((s, lanes))
        lanes, s = lanes[order], s[order]
        keep = np.ones(lanes.shape[0], bool)
        keep[1:] = (lanes[1:] != lanes[:-1]) | (np.diff(s) > 8.0)
        parked = self.parked_at_start
        lanes, s = lanes[keep][:cap], s[keep][:cap]
        slots = np.arange(lanes.shape[0])
        self.lane[slots], self.s[slots] = lanes, s
        self.speed[slots] = 0.5 * net.speed_limit[lanes]
        self._new_drivers(slots)
        pslots = slots.shape[0] + np.arange(parked.shape[0])
        self.lane[pslots] = net.kerb_lane[parked]
        self._new_drivers(pslots)
        self._park(pslots, parked)
        self.heading = self._tangent_heading()
        self.leave_out_overlapping(np.zeros((0, 2)))

    def leave_out_overlapping(self, peds_xy: np.ndarray) -> None:
        """Leave out (deactivate) one vehicle of an overlapping pair, with the pedestrians standing at
        `peds_xy` (Q, 2), until no pair is left: the state the first step starts from has none, which is what
        lets `_guarantee` end. Draws nothing from the rng; with no overlap it changes nothing."""
        xy = self.positions()
        pairs = self._overlap_keys(xy, self.heading, peds_xy)
        while pairs.shape[0]:  # each pass deactivates a live vehicle (the lower index of a pair is a vehicle)
            first = pairs[:1] // (self.slots + peds_xy.shape[0])
            self.active[first] = False
            self.uid[first] = -1
            self.slot_taken[self.kerb[first]] = False
            pairs = self._overlap_keys(xy, self.heading, peds_xy)
        self.pairs = pairs  # overlapping pairs of the current state (kept empty from the first step on)
        self.xy = self.positions()  # positions of the current state (updated by every step)

    def _park(self, slots: np.ndarray, kerb: np.ndarray) -> None:
        """Make vehicles `slots` stand in kerb slots `kerb` (the slot's lane row, arc length, kerb offset)."""
        net = self.net
        self.parked[slots] = True
        self.kerb[slots] = kerb
        self.slot_taken[kerb] = True
        self.lane[slots] = net.kerb_lane[kerb]
        self.s[slots] = net.kerb_s[kerb]
        self.speed[slots] = 0.0
        self.shift0[slots] = -KERB_OFFSET
        self.lc_t[slots], self.lc_T[slots] = 0.0, np.inf  # the profile holds the kerb offset
        self.bias[slots] = 0.0
        self.park_slot[slots] = -1

    def _lane_change_profile(self) -> np.ndarray:
        """(V,) lateral offset (m, left +) still left of a lane change or pull-out: cosine from shift0 to 0."""
        return self.shift0 * _smooth(self.lc_t / self.lc_T)

    def _shift(self) -> np.ndarray:
        """(V,) lateral offset from the lane centerline: lane change / pull-out profile, driver bias, corner cut."""
        lane = np.where(self.active, self.lane, -1)
        profile = self._lane_change_profile()
        pulling_in = self.park_slot >= 0
        if pulling_in.any():
            dist = self.kerb_s[self.park_slot] - self.s
            profile = np.where(pulling_in, -KERB_OFFSET * _smooth(dist / PULL_IN_M), profile)
        frac = np.clip(self.s / self.length[lane], 0.0, 1.0)
        cut = self.cut * np.sin(np.pi * frac) * self.turn_sign[lane]
        moving = ~self.parked
        return profile + np.where(moving, self.bias * (1 - np.abs(self.turn_sign[lane])) + cut, 0.0)

    def _frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Centerline point (x, y) and unit tangent (x, y), each (V,), at each slot's (lane, s)."""
        net = self.net
        lane = np.where(self.active, self.lane, 0)
        spacing = net.spacing[lane]
        u = self.s / spacing
        seg = np.clip(u.astype(np.int64), 0, net.points.shape[1] - 2)
        t = np.clip(u - seg, 0.0, 1.0)
        flat = lane * net.points.shape[1] + seg  # index of point (lane, seg) in the flat (L * P,) coordinates
        x0, y0 = self._points_x[flat], self._points_y[flat]
        dx, dy = self._points_x[flat + 1] - x0, self._points_y[flat + 1] - y0
        return x0 + t * dx, y0 + t * dy, dx / spacing, dy / spacing

    def _tangent_heading(self) -> np.ndarray:
        _, _, tx, ty = self._frame()
        return np.where(self.active, np.arctan2(ty, tx), 0.0)

    def positions(self) -> np.ndarray:
        """(V, 2) xy of every slot (0 where inactive): centerline point at arc length s plus the lateral shift
        along the left normal (-ty, tx)."""
        bx, by, tx, ty = self._frame()
        shift = self._shift()
        xy = np.stack([bx + -ty * shift, by + tx * shift], axis=1)
        return np.where(self.active[:, None], xy, 0.0)

    def _green(self) -> np.ndarray:
        """(J, 2) bool: may a vehicle enter on phase 0 / 1 at each signal now."""
        net = self.net
        cycle = net.signal_cycle
        tau = np.mod(self.time + self.signal_offset, cycle)
        g0 = net.signal_split * (cycle - 2 * AMBER)
        return np.stack([tau < g0, (tau >= g0 + AMBER) & (tau < cycle - AMBER)], axis=1)

    def _overlap_keys(self, xy: np.ndarray, heading: np.ndarray, peds: np.ndarray) -> np.ndarray:
        """Sorted int64 keys i * N + j of overlapping body pairs; bodies are vehicle slots 0..V-1, then
        pedestrians V.. (N = V + Q)."""
        v = xy.shape[0]
        live = np.flatnonzero(self.active)
        all_xy = np.concatenate([xy[live], peds])
        all_h = np.concatenate([heading[live], np.zeros(peds.shape[0])])
        is_veh = np.concatenate([np.ones(live.shape[0], bool), np.zeros(peds.shape[0], bool)])
        pairs = overlapping(all_xy, all_h, is_veh)
        index = np.concatenate([live, v + np.arange(peds.shape[0])])
        return np.unique(index[pairs[:, 0]] * (v + peds.shape[0]) + index[pairs[:, 1]])

    # --- route entries for queries on lanes -------------------------------------------------------
    def _entry_keys(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unsorted (key = lane * _KEY + s, slot, lane) of the entries `_entries` sorts."""
        moving = np.flatnonzero(self.active & ~self.parked)
        lane, s = self.lane[moving], self.s[moving]
        n1, n2 = self.next1[moving], self.next2[moving]
        s1 = s - self.length[lane]
        s2 = s1 - self.length[np.where(n1 >= 0, n1, -1)]
        ok1, ok2 = n1 >= 0, (n1 >= 0) & (n2 >= 0)
        # a vehicle changing lanes still blocks the lane it leaves while it is mostly in it
        profile = self._lane_change_profile()[moving]
        origin = np.where(profile < 0, self.net.right_row[lane], self.net.left_row[lane])
        ok0 = (np.abs(profile) > 1.2) & (origin >= 0) & (self.kerb[moving] < 0)
        lanes = np.concatenate([lane, n1[ok1], n2[ok2], origin[ok0]])
        pos = np.concatenate([s, s1[ok1], s2[ok2], s[ok0]])
        slots = np.concatenate([moving, moving[ok1], moving[ok2], moving[ok0]])
        return lanes * _KEY + pos, slots, lanes

    def _entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Sorted (key, speed, slot, lane) of every moving vehicle on its lane and projected onto its next
        two planned lanes (s minus the length still ahead of it), so zone and leader queries see vehicles
        that are about to arrive."""
        key, slots, lanes = self._entry_keys()
        order = np.argsort(key, kind="stable")
        return key[order], self.speed[slots[order]], slots[order], lanes[order]

    def _first_on(self, rows: np.ndarray) -> np.ndarray:
        """(E,) arc length of the first entry (as `_entries` has them) on each lane of `rows` (E,), counting
        from rows * _KEY - 1000 on, inf where none: the first key at or after that bound, when it is on the
        lane (lanes are shorter than _KEY / 2, so no other lane's key lies between), without sorting."""
        key, _, lanes = self._entry_keys()
        index = np.full(self.net.num_lanes + 1, -1)
        index[rows] = np.arange(rows.shape[0])
        e = index[lanes]
        take = (e >= 0) & (key >= (rows * _KEY - 1e3)[e])
        first = np.full(rows.shape[0], np.inf)
        np.minimum.at(first, e[take], key[take])
        return np.where(np.isfinite(first), first - rows * _KEY, np.inf)

    def _zone_state(
        self, keys: np.ndarray, speeds: np.ndarray, lanes: np.ndarray, lane: np.ndarray, enter: np.ndarray,
        leave: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per zone (lane, [enter, leave]): is a body in it, and the time to arrival of the nearest one before it."""
        lo = lane * _KEY + enter - HALF - ZONE_MARGIN
        hi = lane * _KEY + leave + HALF + ZONE_MARGIN
        i0 = np.searchsorted(keys, lo, side="left")
        i1 = np.searchsorted(keys, hi, side="right")
        occupied = i1 > i0
        before = np.maximum(i0 - 1, 0)
        has = (i0 > 0) & (lanes[before] == lane) if keys.shape[0] else np.zeros(lane.shape[0], bool)
        dist = lo - keys[before] if keys.shape[0] else np.full(lane.shape[0], np.inf)
        tta = np.where(has, dist / np.maximum(speeds[before] if keys.shape[0] else 1.0, 0.5), np.inf)
        return occupied, tta

    @staticmethod
    def _route_rows(
        route: np.ndarray, csr: tuple[np.ndarray, np.ndarray, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(veh, k, r) for every table row r of every route lane route[veh, k] >= 0 (route (V, K)), in the
        order of the entries of `rows_of_lane[route]` >= 0, without building that (V, 3, C) array; `csr` is
        `_csr(rows_of_lane)`."""
        flat, start, count = csr
        where = np.flatnonzero(route.reshape(-1) >= 0)  # (veh, k) pairs, veh-major
        lane = route.reshape(-1)[where]
        n = count[lane]
        pos = np.repeat(where, n)
        first = np.repeat(start[lane], n) + (np.arange(pos.shape[0]) - np.repeat(np.cumsum(n) - n, n))
        width = route.shape[1]
        return pos // width, pos % width, flat[first]

    def _yield_gap(self, keys, speeds, lanes, crossing_busy: np.ndarray) -> np.ndarray:
        """(V,) distance to the nearest line the vehicle must stop at for a conflict zone or a crosswalk."""
        t, v = self.table, self.slots
        gap = np.full(v, np.inf)
        route = np.stack([self.lane, self.next1, self.next2], axis=1)  # (V, 3)
        route = np.where(self.active[:, None] & ~self.parked[:, None], route, -1)
        ahead = np.zeros((v, 3))
        ahead[:, 1] = self.length[np.where(route[:, 0] >= 0, route[:, 0], -1)]
        ahead[:, 2] = ahead[:, 1] + self.length[np.where(route[:, 1] >= 0, route[:, 1], -1)]
        own_s = self.s[:, None] - ahead  # (V, 3) position projected onto each route lane
        reach = np.maximum(30.0, 5.0 * self.speed)
        blocked_any = np.zeros(v, bool)
        if t.lane.shape[0]:
            veh, k, r = self._route_rows(route, self._zone_rows)
            dist = self._zone_line[r] - own_s[veh, k]
            near = (dist >= 0) & (dist < reach[veh])
            veh, k, r, dist = veh[near], k[near], r[near], dist[near]
            occ, tta = self._zone_state(keys, speeds, lanes, t.other[r], t.other_enter[r], t.other_leave[r])
            # a junction is not entered while a zone inside it is blocked ("don't block the box"); only a
            # permissive left turn moves up to the zone where it gives way to oncoming traffic
            entry = -own_s[veh, k] - HALF - 0.3
            box = (k >= 1) & self.is_junction[t.lane[r]] & (entry >= 0) & ~(t.yields[r] & self.is_left[t.lane[r]])
            line = np.where(box, np.minimum(entry, dist), dist)
            own_tta = dist / np.maximum(self.speed[veh], 0.5)
            clear = (dist + t.leave[r] - t.enter[r] + VEHICLE_LENGTH) / np.maximum(self.speed[veh], 2.0)
            need = np.maximum(self.critical_gap[veh], clear + 1.0)
            waived = self.blocked_s[veh] > DEADLOCK_S
            give_way = t.yields[r] & (tta < need) & ~waived
            first = t.first_come[r] & (tta < np.minimum(own_tta, 6.0)) & ~waived
            block = occ | give_way | first
            stop_dist = np.where(block, line, np.inf)
            np.minimum.at(gap, veh, stop_dist)
            blocked_any[veh[block]] = True
        if t.walk_lane.shape[0] and crossing_busy.any():
            veh, k, r = self._route_rows(route, self._walk_rows)
            dist = self._walk_line[r] - own_s[veh, k]
            block = (dist >= 0) & (dist < reach[veh]) & crossing_busy[t.walk_crossing[r]]
            np.minimum.at(gap, veh[block], dist[block])
            blocked_any[veh[block]] = True
        # hesitation: a driver released from a wait takes a moment before moving off
        released = self.was_blocked & ~blocked_any & (self.speed < 0.5)
        self.hesitate[released] = self.rng.uniform(0.2, 1.5, int(released.sum()))
        self.was_blocked = blocked_any
        hold = (self.hesitate > 0) & ~blocked_any
        self.hesitate = np.maximum(self.hesitate - DT, 0.0)
        gap = np.where(hold, np.minimum(gap, 0.0), gap)
        self.blocked_s = np.where(blocked_any & (self.speed < 0.5), self.blocked_s + DT, 0.0)
        return gap

    def crossing_clear(self, keys: np.ndarray, speeds: np.ndarray, lanes: np.ndarray) -> np.ndarray:
        """(X,) may a pedestrian step onto each crosswalk now (no vehicle in it or arriving within 4 s)."""
        t = self.table
        n_x = self.net.crosswalks.shape[0]
        ok = np.ones(n_x, bool)
        if t.walk_lane.shape[0] == 0:
            return ok
        occ, tta = self._zone_state(keys, speeds, lanes, t.walk_lane, t.walk_enter, t.walk_leave)
        busy = occ | (tta < 4.0)
        ok[t.walk_crossing[busy]] = False
        return ok

    # --- one step -----------------------------------------------------------------------------------
    def step(self, peds: Pedestrians | None = None) -> None:
        """Advance 0.1 s. `peds`: the pedestrians sharing the roads (None: nobody walks)."""
        if peds is None:
            peds = self._nobody = getattr(self, "_nobody", None) or Pedestrians(
                self.net, 0.0, np.random.default_rng(0), first_uid=10**9
            )
        style, rng = self.style, self.rng
        before = {name: getattr(self, name).copy() for name in self._STATE}
        self._was_active = before["active"]
        old_xy = self.xy
        keys, speeds, slots, lanes = self._entries()
        peds.step(DT, self.crossing_clear(keys, speeds, lanes))

        # leader: the first entry ahead on the current lane, else on the next, else on the one after (others'
        # projections included, so a vehicle about to merge in front is followed)
        lane = np.where(self.active & ~self.parked, self.lane, -1)
        n_v = self.slots
        gap, lead_v = np.full(n_v, np.inf), np.zeros(n_v)
        to_end = self.length[lane] - self.s
        own_proj = (self.s, -to_end, -to_end - self.length[self.next1])
        if keys.shape[0]:
            for route_lane, own in zip((lane, self.next1, self.next2), own_proj):
                probe = np.where(route_lane >= 0, route_lane * _KEY + own + 1e-6, -np.inf)
                idx = np.minimum(np.searchsorted(keys, probe, side="right"), keys.shape[0] - 1)
                dist = keys[idx] - route_lane * _KEY - own
                take = (
                    (route_lane >= 0) & (lanes[idx] == route_lane) & (slots[idx] != np.arange(n_v))
                    & (dist > 0) & ~np.isfinite(gap)
                )
                gap = np.where(take, dist, gap)
                lead_v = np.where(take, speeds[idx], lead_v)
        gap = gap - VEHICLE_LENGTH

        # red lights and stop signs as a standing obstacle at the stop line
        green = np.vstack([self._green(), np.ones((1, 2), bool)])
        red1 = (self.signal[self.next1] >= 0) & ~green[self.signal[self.next1], self.phase[self.next1]]
        red2 = (self.signal[self.next2] >= 0) & ~green[self.signal[self.next2], self.phase[self.next2]]
        line1, line2 = to_end - 1.0, to_end + self.length[self.next1] - 1.0
        can_stop = self.speed**2 / (2 * 6.0)
        stop_sign = self.stop[self.next1] & (self.wait < STOP_WAIT)
        stop_gap = np.where((red1 & (line1 > can_stop)) | stop_sign, line1, np.inf)
        stop_gap = np.minimum(
            stop_gap, np.where(red2 & (line2 > can_stop) | self.stop[self.next2], line2, np.inf)
        )
        yield_gap = self._yield_gap(keys, speeds, lanes, peds.crossing_busy())
        yield_gap = np.where(yield_gap > can_stop * 0.5, yield_gap, np.inf)  # committed: cannot stop in time
        park_gap = np.where(self.park_slot >= 0, self.kerb_s[self.park_slot] - self.s, np.inf)
        stop_gap = np.minimum(np.minimum(stop_gap, yield_gap), park_gap)
        lead_v = np.where(stop_gap < gap, 0.0, lead_v)
        gap = np.minimum(gap, stop_gap)
        self.wait = np.where(
            self.stop[self.next1] & (self.speed < 0.3) & (line1 < 4.0), self.wait + DT, self.wait
        )

        # IDM with a desired speed that anticipates slower lanes ahead
        b = style.comfort_decel
        v0 = self.limit[lane] * self.factor
        v0 = np.minimum(v0, np.sqrt((self.limit[self.next1] * self.factor) ** 2 + 2 * b * to_end))
        v0 = np.minimum(
            v0,
            np.sqrt((self.limit[self.next2] * self.factor) ** 2 + 2 * b * (to_end + self.length[self.next1])),
        )
        v0 = np.where(self.park_slot >= 0, np.minimum(v0, 6.0), v0)
        pulling_out = (self.shift0 == -KERB_OFFSET) & (self.lc_t < self.lc_T) & ~self.parked
        v0 = np.where(pulling_out, np.minimum(v0, PULL_OUT_SPEED), v0)
        v0 = np.maximum(v0, 0.5)
        v = self.speed
        s_star = MIN_GAP + np.maximum(
            0.0, v * self.headway + v * (v - lead_v) / (2 * np.sqrt(style.max_accel * b))
        )
        acc = style.max_accel * (1 - (v / v0) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)
        acc = np.clip(acc + rng.normal(0.0, 0.15, v.shape[0]) * (v > 0.5), -8.0, style.max_accel)
        v_new = np.maximum(v + acc * DT, 0.0)
        moving = self.active & ~self.parked
        advance = np.where(moving, np.minimum(v_new * DT, np.maximum(gap - 0.3, 0.0)), 0.0)
        self.speed = advance / DT
        self.s = self.s + advance
        self.lc_t = self.lc_t + DT
        self.cooldown -= DT

        if self.step_count % LANE_CHANGE_EVERY == 0:
            self._change_lanes(keys, lanes, gap)
            self._kerb_moves(keys, lanes)
        self._arrive_parked()
        self._advance_lanes()
        self._spawn()
        self._guarantee(before, old_xy, peds)
        self.still_s = np.where(self.active & ~self.parked & (self.speed < 0.05), self.still_s + DT, 0.0)
        stuck = np.flatnonzero(self.still_s > STUCK_S)
        self._remove(stuck)
        self.time += DT
        self.step_count += 1

    def _guarantee(self, before: dict[str, np.ndarray], old_xy: np.ndarray, peds: Pedestrians) -> None:
        """Put back every body of a new overlapping pair (standing where it was) until no pair is new. The
        state before the step had only `self.pairs`, so every pass puts back at least one body not yet put
        back, and this ends at the latest with every body put back; a pass that finds only bodies already put
        back (an overlap the state before the step had, unrecorded) raises `UnresolvedOverlap` at once."""
        v = self.slots
        n = v + peds.count
        held = np.zeros(n, bool)
        while True:
            xy = self.positions()
            motion = xy - old_xy
            moved = np.sqrt(motion[:, 0] ** 2 + motion[:, 1] ** 2) > 0.02  # as np.linalg.norm(motion, axis=1)
            heading = np.where(moved, np.arctan2(xy[:, 1] - old_xy[:, 1], xy[:, 0] - old_xy[:, 0]), self.heading)
            fresh = self.active & ~before["active"]
            if fresh.any():
                heading = np.where(fresh, self._tangent_heading(), heading)
            pairs = self._overlap_keys(xy, heading, peds.positions())
            new = pairs[~np.isin(pairs, self.pairs)] if self.pairs.shape[0] else pairs
            if new.shape[0] == 0:
                self.heading = np.where(self.active, heading, 0.0)
                self.pairs = pairs
                self.xy = xy
                return
            members = np.unique(np.concatenate([new // n, new % n]))
            if held[members].all():
                pairs_text = ", ".join(f"{int(k // n)}-{int(k % n)}" for k in new[:5])
                raise UnresolvedOverlap(
                    f"step {self.step_count}: bodies {pairs_text} (vehicle slots < {v}, then pedestrians) "
                    "overlap although each was put back where it stood before the step"
                )
            held[members] = True
            self.holds += int(members.shape[0])
            cars, walkers = members[members < v], members[members >= v] - v
            for name in self._STATE:
                getattr(self, name)[cars] = before[name][cars]
            self.speed[cars] = 0.0
            self._retake_kerb_slots()
            peds.hold(walkers)

    def _retake_kerb_slots(self) -> None:
        """Kerb slots taken = those parked cars stand in or cars are pulling into (after a put-back)."""
        self.slot_taken[:] = False
        self.slot_taken[self.kerb[self.active & (self.kerb >= 0)]] = True
        self.slot_taken[self.park_slot[self.active & (self.park_slot >= 0)]] = True

    def _remove(self, slots: np.ndarray) -> None:
        if slots.shape[0] == 0:
            return
        self.active[slots] = False
        self.uid[slots] = -1
        self.lane[slots] = self.net.num_lanes
        self.speed[slots] = 0.0
        freed = self.park_slot[slots]
        self.slot_taken[freed[freed >= 0]] = False
        self.park_slot[slots] = -1

    def _change_lanes(self, keys: np.ndarray, lanes: np.ndarray, gap: np.ndarray) -> None:
        net, rng = self.net, self.rng
        lane = np.where(self.active, self.lane, 0)
        left, right = net.left_row[lane], net.right_row[lane]
        blocked = (gap < 30.0) & (self.speed < 0.8 * net.speed_limit[lane] * self.factor)
        # more lane changes on the approach to a junction (the route is then drawn from the new lane's movements)
        approach = net.lanes.is_intersection[np.maximum(self.next2, 0)] & (self.next2 >= 0)
        rate = np.where(blocked, 0.4, np.where(approach, 0.12, self.style.lane_change_rate))
        want = (
            self.active
            & ~self.parked
            & (self.park_slot < 0)
            & ((left >= 0) | (right >= 0))
            & (self.lc_t >= self.lc_T)
            & (self.cooldown <= 0)
            & (net.length[lane] - self.s > 8.0)
            & (self.speed > 1.0)
            & ~net.lanes.is_intersection[lane]
            & (rng.random(lane.shape[0]) < rate * DT * LANE_CHANGE_EVERY)
        )
        go_left = (left >= 0) & ((right < 0) | (rng.random(lane.shape[0]) < 0.5))
        cand = np.flatnonzero(want)
        if cand.shape[0] == 0 or keys.shape[0] == 0:
            return
        target = np.where(go_left[cand], left[cand], right[cand])
        s = self.s[cand]
        pos = np.searchsorted(keys, target * _KEY + s)
        n = keys.shape[0]
        lead_ok = (pos < n) & (lanes[np.minimum(pos, n - 1)] == target)
        lead_gap = np.where(lead_ok, keys[np.minimum(pos, n - 1)] - target * _KEY - s, np.inf) - VEHICLE_LENGTH
        foll_ok = (pos > 0) & (lanes[np.maximum(pos - 1, 0)] == target)
        foll_gap = np.where(foll_ok, s - (keys[np.maximum(pos - 1, 0)] - target * _KEY), np.inf) - VEHICLE_LENGTH
        v = self.speed[cand]
        ok = (lead_gap > 3.0 + 0.6 * v) & (foll_gap > 4.0 + 1.0 * v) & ((lead_gap > gap[cand] + 5.0) | approach[cand])
        cand, target, moved_left = cand[ok], target[ok], go_left[cand][ok]
        self.shift0[cand] = self._shift()[cand] + np.where(moved_left, -1.0, 1.0) * 3.5
        self.lane[cand] = target
        self.lc_t[cand] = 0.0
        self.lc_T[cand] = rng.uniform(3.0, 5.5, cand.shape[0])
        self.cooldown[cand] = 8.0
        self.next1[cand] = self._choose(target)
        self.next2[cand] = self._choose(self.next1[cand])

    def _kerb_moves(self, keys: np.ndarray, lanes: np.ndarray) -> None:
        """Parked cars pull out into a clear lane; a few moving cars pull into a free kerb slot ahead."""
        net, rng = self.net, self.rng
        if net.kerb_slots.shape[0] == 0 or keys.shape[0] == 0:
            return
        every = DT * LANE_CHANGE_EVERY
        out = np.flatnonzero(self.parked & (rng.random(self.parked.shape[0]) < PULL_OUT_RATE * every))
        if out.shape[0]:
            lane, s = self.lane[out], self.s[out]
            i0 = np.searchsorted(keys, lane * _KEY + s - 35.0)
            i1 = np.searchsorted(keys, lane * _KEY + s + 10.0)
            clear = i1 == i0
            out = out[clear]
            self.slot_taken[self.kerb[out]] = False
            self.parked[out] = False
            self.kerb[out] = -1
            self.shift0[out], self.lc_t[out] = -KERB_OFFSET, 0.0
            self.lc_T[out] = PULL_OUT_S
            self.next1[out] = self._choose(self.lane[out])
            self.next2[out] = self._choose(self.next1[out])
        # pull in: a kerb slot beside the current lane row, 12-30 m ahead, free
        cand = np.flatnonzero(
            self.active & ~self.parked & (self.park_slot < 0) & (self.lc_t >= self.lc_T) & (self.speed < 12.0)
            & (self.speed > 2.0) & (rng.random(self.active.shape[0]) < PARK_RATE * every)
        )
        if cand.shape[0] == 0:
            return
        order = np.argsort(net.kerb_lane, kind="stable")
        kl, ks = net.kerb_lane[order], net.kerb_s[order]
        lane, s = self.lane[cand], self.s[cand]
        j_ahead = np.searchsorted(kl * _KEY + ks, lane * _KEY + s + 12.0)
        j = np.minimum(j_ahead, kl.shape[0] - 1)
        slot = order[j]
        rear = order[np.maximum(j - 1, 0)]
        rear_free = (j == 0) | (kl[np.maximum(j - 1, 0)] != lane) | (ks[j] - ks[np.maximum(j - 1, 0)] > 8.0)
        rear_free |= ~self.slot_taken[rear]
        ok = (j_ahead < kl.shape[0]) & (kl[j] == lane) & (ks[j] - s < 30.0) & ~self.slot_taken[slot] & rear_free
        cand, slot = cand[ok], slot[ok]
        slot, first = np.unique(slot, return_index=True)
        cand = cand[first]
        self.park_slot[cand] = slot
        self.slot_taken[slot] = True

    def _arrive_parked(self) -> None:
        arrived = np.flatnonzero(
            (self.park_slot >= 0) & (self.kerb_s[self.park_slot] - self.s < 0.4) & (self.speed < 0.5)
        )
        if arrived.shape[0]:
            kerb = self.park_slot[arrived]
            self._park(arrived, kerb)

    def _advance_lanes(self) -> None:
        over = np.flatnonzero(
            self.active & ~self.parked & (self.s >= self.net.length[np.where(self.active, self.lane, 0)])
        )
        if over.shape[0] == 0:
            return
        self.s[over] -= self.net.length[self.lane[over]]
        self.lane[over] = self.next1[over]
        self.next1[over] = self.next2[over]
        self.next2[over] = self._choose(self.next1[over])
        self.wait[over] = 0.0
        gone = over[self.lane[over] < 0]
        self._remove(gone)

    def _spawn(self) -> None:
        net, rng = self.net, self.rng
        entries = net.entry_rows
        first_s = self._first_on(entries)
        wave = 1.0 + 0.6 * np.sin(2 * np.pi * self.time / self.cfg.inflow_period_s + self.entry_phase)
        arrive = rng.random(entries.shape[0]) < self.entry_rate * wave * DT
        pick = arrive & (first_s > 15.0)
        lanes_new, room = entries[pick], first_s[pick]
        if lanes_new.shape[0]:  # nobody enters onto a spot another body is on (junction exits, crossings)
            live = self.xy[self.active]
            start = net.points[lanes_new, 0]
            near = np.linalg.norm(start[:, None] - live[None], axis=2).min(axis=1, initial=np.inf)
            lanes_new, room = lanes_new[near > 6.0], room[near > 6.0]
        free = np.flatnonzero(~self.active & ~self._was_active)[: lanes_new.shape[0]]  # not freed this step
        lanes_new, room = lanes_new[: free.shape[0]], room[: free.shape[0]]
        if free.shape[0] == 0:
            return
        self.lane[free], self.s[free] = lanes_new, 0.0
        self._new_drivers(free)
        self.speed[free] = np.minimum(0.9 * net.speed_limit[lanes_new] * self.factor[free], np.sqrt(np.maximum(room - 10.0, 0.0)))

    def record_lane(self) -> np.ndarray:
        return np.where(self.active & ~self.parked, self.lane, -1)


def start_traffic(
    net: RoadNetwork, style: CityStyle, cfg: SimConfig, rng: np.random.Generator
) -> tuple[_Traffic, Pedestrians]:
    """The initial vehicles and pedestrians, with no two bodies overlapping: a vehicle on a walker's spot (a
    parked car on a sidewalk's edge, say) is left out."""
    traffic = _Traffic(net, style, cfg, rng)
    peds = Pedestrians(net, style.pedestrians_per_sidewalk, rng, first_uid=10**9)
    traffic.leave_out_overlapping(peds.positions())
    return traffic, peds


def simulate(net: RoadNetwork, style: CityStyle, cfg: SimConfig, rng: np.random.Generator,
             with_holds: bool = False) -> SimRecord | tuple[SimRecord, int]:
    """Run warm-up then record every step (10 Hz) for `cfg.record_s` seconds; with `with_holds` also the
    number of bodies put back to prevent an overlap."""
    traffic, peds = start_traffic(net, style, cfg, rng)
    for _ in range(round(cfg.warmup_s / DT)):
        traffic.step(peds)
    steps = round(cfg.record_s / DT)
    v, q = traffic.slots, peds.count
    positions = np.zeros((steps, v + q, 2))
    uid = np.full((steps, v + q), -1, np.int64)
    lane = np.full((steps, v + q), -1, np.int32)
    heading = np.zeros((steps, v + q))
    start = traffic.time
    for k in range(steps):
        positions[k, :v] = traffic.xy
        positions[k, v:] = peds.positions()
        heading[k, :v] = traffic.heading
        heading[k, v:] = peds.heading()
        uid[k, :v] = traffic.uid
        uid[k, v:] = peds.uid
        lane[k, :v] = traffic.record_lane()
        traffic.step(peds)
    is_vehicle = np.arange(v + q) < v
    record = SimRecord(
        positions=positions, uid=uid, lane=lane, heading=heading, is_vehicle=is_vehicle, start_time=start
    )
    return (record, traffic.holds) if with_holds else record
