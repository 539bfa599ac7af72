"""The traffic simulation's state and its step: vehicle slots (lane, arc length, speed, lateral offset, driver
traits), the initial vehicles, positions, signals, IDM car-following with the stops and gaps ahead, lane
advances, spawns and removals. Route queries, manoeuvres and the no-overlap guarantee are mixins
(`traffic_queries`, `traffic_moves`, `traffic_overlaps`); `traffic.simulate` drives it.
"""

from __future__ import annotations

import numpy as np

from fltp_flower.data.synthetic.bodies import VEHICLE_LENGTH
from fltp_flower.data.synthetic.cities import CityStyle
from fltp_flower.data.synthetic.conflicts import conflicts_of
from fltp_flower.data.synthetic.network import TURN_LEFT, TURN_RIGHT, RoadNetwork
from fltp_flower.data.synthetic.pedestrians import Pedestrians
from fltp_flower.data.synthetic.traffic_moves import _Manoeuvres
from fltp_flower.data.synthetic.traffic_overlaps import _NoOverlap
from fltp_flower.data.synthetic.traffic_params import (
    _KEY,
    AMBER,
    DT,
    HALF,
    KERB_OFFSET,
    LANE_CHANGE_EVERY,
    MIN_GAP,
    PULL_IN_M,
    PULL_OUT_SPEED,
    STOP_WAIT,
    STUCK_S,
    ZONE_MARGIN,
    SimConfig,
)
from fltp_flower.data.synthetic.traffic_queries import _RouteQueries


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


class _Traffic(_RouteQueries, _Manoeuvres, _NoOverlap):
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
