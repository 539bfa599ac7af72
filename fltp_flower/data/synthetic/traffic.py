"""Vectorised traffic simulation on a `RoadNetwork`: IDM car-following, signals, stop signs, lane changes,
random route choice at junctions, time-varying inflow, pedestrians walking sidewalks.

One `simulate` call runs a whole city for warm-up + recording time; every per-step operation is a numpy
array operation over all vehicle slots (no per-vehicle Python loop). Vehicle slots are reused: a vehicle
that leaves the city frees its slot, and a newly entering vehicle gets a new, never reused track uid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fltp_flower.data.synthetic.cities import CityStyle
from fltp_flower.data.synthetic.network import RoadNetwork
from fltp_flower.data.synthetic.pedestrians import Pedestrians

DT = 0.1  # s, Argoverse's 10 Hz
VEHICLE_LENGTH = 4.5  # m, bumper-to-bumper gap = centre distance - this
MIN_GAP = 2.0  # IDM s0, m
AMBER = 4.0  # s of amber + all-red at the end of each green phase
LATERAL_SPEED = 1.2  # m/s during a lane change
STOP_WAIT = 1.5  # s a vehicle stands at a stop sign before it goes
LANE_CHANGE_EVERY = 4  # steps between lane-change decisions (the attempt rate is scaled to match)
_KEY = 1.0e5  # sort key = lane * _KEY + s (lanes are shorter than this)


@dataclass(frozen=True)
class SimConfig:
    """One simulation run. `density` in vehicles per lane-km at start, `inflow` vehicles/s per entry lane."""

    warmup_s: float
    record_s: float
    max_vehicles: int
    density: float
    inflow: float
    inflow_period_s: float = 90.0


@dataclass(frozen=True)
class SimRecord:
    """Recorded steps. S steps, A = V vehicle slots + Q pedestrians.

    Attributes:
        positions: (S, A, 2) float64 city-frame xy (0 where inactive).
        uid: (S, A) int64 track uid, -1 where the slot is inactive. Uids are never reused.
        lane: (S, A) int32 lane row of a vehicle, -1 for pedestrians and inactive slots.
        start_time: simulation time (s) of the first recorded step.
    """

    positions: np.ndarray
    uid: np.ndarray
    lane: np.ndarray
    start_time: float


def _density_field(net: RoadNetwork, rng: np.random.Generator, xy: np.ndarray) -> np.ndarray:
    """(M,) positive spatial density multiplier at points xy (M, 2): a few random hot spots."""
    lo, hi = net.points.reshape(-1, 2).min(0), net.points.reshape(-1, 2).max(0)
    centres = rng.uniform(lo, hi, size=(3, 2))
    amp = rng.uniform(0.5, 2.0, size=3)
    sigma = 0.2 * float(np.max(hi - lo))
    d2 = ((xy[:, None, :] - centres[None]) ** 2).sum(-1)
    field = np.exp((amp * np.exp(-d2 / (2 * sigma**2))).sum(1))
    return field / field.mean()


class _Traffic:
    """Mutable simulation state; arrays of length V (vehicle slots)."""

    def __init__(self, net: RoadNetwork, style: CityStyle, cfg: SimConfig, rng: np.random.Generator) -> None:
        self.net, self.style, self.cfg, self.rng = net, style, cfg, rng
        n_l = net.num_lanes
        self.length = np.append(net.length, np.inf)  # index -1 (no lane) -> sentinel
        self.limit = np.append(net.speed_limit, np.inf)
        self.signal = np.append(net.signal_node, -1)
        self.phase = np.append(net.signal_phase, 0)
        self.stop = np.append(net.stop_controlled, False)
        self.signal_offset = net.signal_offset + rng.uniform(0, net.signal_cycle)
        v = cfg.max_vehicles
        self.active = np.zeros(v, bool)
        self.uid = np.full(v, -1, np.int64)
        self.lane = np.full(v, n_l, np.int64)
        self.s = np.zeros(v)
        self.speed = np.zeros(v)
        self.offset = np.zeros(v)  # lateral offset (m, left positive) while changing lanes
        self.next1 = np.full(v, -1, np.int64)
        self.next2 = np.full(v, -1, np.int64)
        self.factor = np.ones(v)
        self.headway = np.ones(v)
        self.wait = np.zeros(v)
        self.cooldown = np.zeros(v)
        self.next_uid = 1
        self.time = 0.0
        self.step_count = 0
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
        lo, hi = self.style.speed_factor
        self.factor[slots] = self.rng.uniform(lo, hi, slots.shape[0])
        self.headway[slots] = self.rng.uniform(*self.style.headway, slots.shape[0])
        self.uid[slots] = self.next_uid + np.arange(slots.shape[0])
        self.next_uid += int(slots.shape[0])
        self.active[slots] = True
        self.offset[slots] = 0.0
        self.wait[slots] = 0.0
        self.cooldown[slots] = 0.0
        self.next1[slots] = self._choose(self.lane[slots])
        self.next2[slots] = self._choose(self.next1[slots])

    def _populate(self) -> None:
        """Initial vehicles: Poisson per lane from the density field, spaced >= 8 m on a lane."""
        net, rng = self.net, self.rng
        mid = net.points[:, net.points.shape[1] // 2]
        mean = self.cfg.density * net.length / 1000.0 * _density_field(net, rng, mid)
        counts = rng.poisson(mean)
        lanes = np.repeat(np.arange(net.num_lanes), counts)
        s = rng.uniform(0, net.length[lanes])
        order = np.lexsort((s, lanes))
        lanes, s = lanes[order], s[order]
        keep = np.ones(lanes.shape[0], bool)
        keep[1:] = (lanes[1:] != lanes[:-1]) | (np.diff(s) > 8.0)
        lanes, s = lanes[keep][: self.cfg.max_vehicles], s[keep][: self.cfg.max_vehicles]
        slots = np.arange(lanes.shape[0])
        self.lane[slots], self.s[slots] = lanes, s
        self.speed[slots] = 0.5 * net.speed_limit[lanes]
        self._new_drivers(slots)

    def positions(self) -> np.ndarray:
        """(V, 2) xy of every slot (0 where inactive): centerline point at arc length s, plus the lateral offset."""
        net = self.net
        lane = np.where(self.active, self.lane, 0)
        spacing = net.spacing[lane]
        u = self.s / spacing
        seg = np.clip(u.astype(np.int64), 0, net.points.shape[1] - 2)
        t = np.clip(u - seg, 0.0, 1.0)[:, None]
        p0, p1 = net.points[lane, seg], net.points[lane, seg + 1]
        tangent = (p1 - p0) / spacing[:, None]
        left = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        xy = p0 + t * (p1 - p0) + left * self.offset[:, None]
        return np.where(self.active[:, None], xy, 0.0)

    def _green(self) -> np.ndarray:
        """(J, 2) bool: may a vehicle enter on phase 0 / 1 at each signal now."""
        net = self.net
        cycle = net.signal_cycle
        tau = np.mod(self.time + self.signal_offset, cycle)
        g0 = net.signal_split * (cycle - 2 * AMBER)
        return np.stack([tau < g0, (tau >= g0 + AMBER) & (tau < cycle - AMBER)], axis=1)

    # --- one step -----------------------------------------------------------------------------------
    def step(self) -> None:
        net, style, rng = self.net, self.style, self.rng
        n_l = net.num_lanes
        lane_key = np.where(self.active, self.lane, n_l)
        key = lane_key * _KEY + self.s
        order = np.argsort(key, kind="stable")
        s_lane, s_pos, s_speed, s_key = lane_key[order], self.s[order], self.speed[order], key[order]
        n_veh = order.shape[0]
        # first (lowest s) vehicle of every lane; the extra last entry (index -1 = no lane) has none
        lanes = np.arange(n_l)
        first = np.minimum(np.searchsorted(s_lane, lanes), n_veh - 1)
        has = s_lane[first] == lanes
        first_s = np.append(np.where(has, s_pos[first], np.inf), np.inf)
        first_v = np.append(np.where(has, s_speed[first], 0.0), 0.0)

        # leader on the same lane, else the first vehicle one or two lanes ahead on the planned route
        same = np.zeros(n_veh, bool)
        same[:-1] = s_lane[1:] == s_lane[:-1]
        gap_sorted = np.full(n_veh, np.inf)
        gap_sorted[:-1] = np.where(same[:-1], s_pos[1:] - s_pos[:-1], np.inf)
        lead_sorted = np.zeros(n_veh)
        lead_sorted[:-1] = np.where(same[:-1], s_speed[1:], 0.0)
        gap, lead_v = np.empty(n_veh), np.empty(n_veh)
        gap[order], lead_v[order] = gap_sorted, lead_sorted
        to_end = self.length[np.where(self.active, self.lane, -1)] - self.s
        ahead1 = to_end + first_s[self.next1]
        ahead2 = to_end + self.length[self.next1] + first_s[self.next2]
        use1 = ~np.isfinite(gap) & np.isfinite(ahead1)
        use2 = ~np.isfinite(gap) & ~use1 & np.isfinite(ahead2)
        gap = np.where(use1, ahead1, np.where(use2, ahead2, gap)) - VEHICLE_LENGTH
        lead_v = np.where(use1, first_v[self.next1], np.where(use2, first_v[self.next2], lead_v))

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
        lead_v = np.where(stop_gap < gap, 0.0, lead_v)
        gap = np.minimum(gap, stop_gap)
        self.wait = np.where(
            self.stop[self.next1] & (self.speed < 0.3) & (line1 < 4.0), self.wait + DT, self.wait
        )

        # IDM with a desired speed that anticipates slower lanes ahead
        b = style.comfort_decel
        v0 = self.limit[np.where(self.active, self.lane, -1)] * self.factor
        v0 = np.minimum(v0, np.sqrt((self.limit[self.next1] * self.factor) ** 2 + 2 * b * to_end))
        v0 = np.minimum(
            v0,
            np.sqrt((self.limit[self.next2] * self.factor) ** 2 + 2 * b * (to_end + self.length[self.next1])),
        )
        v0 = np.maximum(v0, 0.5)
        v = self.speed
        s_star = MIN_GAP + np.maximum(
            0.0, v * self.headway + v * (v - lead_v) / (2 * np.sqrt(style.max_accel * b))
        )
        acc = style.max_accel * (1 - (v / v0) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)
        acc = np.clip(acc + rng.normal(0.0, 0.15, n_veh) * (v > 0.5), -9.0, style.max_accel)
        v_new = np.maximum(v + acc * DT, 0.0)
        advance = np.minimum(v_new * DT, np.maximum(gap - 0.5, 0.0))
        self.speed = np.where(self.active, advance / DT, 0.0)
        self.s = self.s + np.where(self.active, advance, 0.0)
        self.offset = np.sign(self.offset) * np.maximum(np.abs(self.offset) - LATERAL_SPEED * DT, 0.0)
        self.cooldown -= DT

        if self.step_count % LANE_CHANGE_EVERY == 0:
            self._change_lanes(s_lane, s_pos, s_speed, s_key, gap)
        self._advance_lanes()
        self._spawn(first_s)
        self.time += DT
        self.step_count += 1

    def _change_lanes(self, s_lane, s_pos, s_speed, s_key, gap) -> None:
        net, rng = self.net, self.rng
        lane = np.where(self.active, self.lane, 0)
        left, right = net.left_row[lane], net.right_row[lane]
        blocked = (gap < 30.0) & (self.speed < 0.8 * net.speed_limit[lane] * self.factor)
        rate = np.where(blocked, 0.4, self.style.lane_change_rate)
        want = (
            self.active
            & ((left >= 0) | (right >= 0))
            & (np.abs(self.offset) < 1e-6)
            & (self.cooldown <= 0)
            & (net.length[lane] - self.s > 8.0)
            & (self.speed > 1.0)
            & (rng.random(lane.shape[0]) < rate * DT * LANE_CHANGE_EVERY)
        )
        go_left = (left >= 0) & ((right < 0) | (rng.random(lane.shape[0]) < 0.5))
        cand = np.flatnonzero(want)
        if cand.shape[0] == 0:
            return
        target = np.where(go_left[cand], left[cand], right[cand])
        s = self.s[cand]
        pos = np.searchsorted(s_key, target * _KEY + s)
        n = s_lane.shape[0]
        lead_ok = pos < n
        lead_ok[lead_ok] = s_lane[pos[lead_ok]] == target[lead_ok]
        lead_gap = np.where(lead_ok, s_pos[np.minimum(pos, n - 1)] - s, np.inf) - VEHICLE_LENGTH
        foll_ok = pos > 0
        foll_ok[foll_ok] = s_lane[pos[foll_ok] - 1] == target[foll_ok]
        foll_gap = np.where(foll_ok, s - s_pos[np.maximum(pos - 1, 0)], np.inf) - VEHICLE_LENGTH
        foll_v = np.where(foll_ok, s_speed[np.maximum(pos - 1, 0)], 0.0)
        v = self.speed[cand]
        ok = (lead_gap > 3.0 + 0.6 * v) & (foll_gap > 3.0 + 0.8 * foll_v) & (lead_gap > gap[cand] + 5.0)
        cand, target, moved_left = cand[ok], target[ok], go_left[cand][ok]
        self.lane[cand] = target
        self.offset[cand] = np.where(moved_left, -1.0, 1.0) * 3.5
        self.cooldown[cand] = 8.0
        self.next1[cand] = self._choose(target)
        self.next2[cand] = self._choose(self.next1[cand])

    def _advance_lanes(self) -> None:
        over = np.flatnonzero(self.active & (self.s >= self.net.length[np.where(self.active, self.lane, 0)]))
        if over.shape[0] == 0:
            return
        self.s[over] -= self.net.length[self.lane[over]]
        self.lane[over] = self.next1[over]
        self.next1[over] = self.next2[over]
        self.next2[over] = self._choose(self.next1[over])
        self.wait[over] = 0.0
        gone = over[self.lane[over] < 0]
        self.active[gone] = False
        self.uid[gone] = -1
        self.lane[gone] = self.net.num_lanes
        self.speed[gone] = 0.0

    def _spawn(self, first_s: np.ndarray) -> None:
        net, rng = self.net, self.rng
        entries = net.entry_rows
        wave = 1.0 + 0.6 * np.sin(2 * np.pi * self.time / self.cfg.inflow_period_s + self.entry_phase)
        arrive = rng.random(entries.shape[0]) < self.entry_rate * wave * DT
        lanes = entries[arrive & (first_s[entries] > 15.0)]
        free = np.flatnonzero(~self.active)[: lanes.shape[0]]
        lanes = lanes[: free.shape[0]]
        if free.shape[0] == 0:
            return
        self.lane[free], self.s[free] = lanes, 0.0
        self._new_drivers(free)
        self.speed[free] = np.minimum(
            0.9 * net.speed_limit[lanes] * self.factor[free], np.sqrt(np.maximum(first_s[lanes] - 10.0, 0.0))
        )


def simulate(net: RoadNetwork, style: CityStyle, cfg: SimConfig, rng: np.random.Generator) -> SimRecord:
    """Run warm-up then record every step (10 Hz) for `cfg.record_s` seconds."""
    traffic = _Traffic(net, style, cfg, rng)
    peds = Pedestrians(net, style.pedestrians_per_sidewalk, rng, first_uid=10**9)
    for _ in range(round(cfg.warmup_s / DT)):
        traffic.step()
        peds.step(DT)
    steps = round(cfg.record_s / DT)
    v, q = cfg.max_vehicles, peds.s.shape[0]
    positions = np.zeros((steps, v + q, 2))
    uid = np.full((steps, v + q), -1, np.int64)
    lane = np.full((steps, v + q), -1, np.int32)
    start = traffic.time
    for k in range(steps):
        positions[k, :v] = traffic.positions()
        positions[k, v:] = peds.positions()
        uid[k, :v] = traffic.uid
        uid[k, v:] = peds.uid
        lane[k, :v] = np.where(traffic.active, traffic.lane, -1)
        traffic.step()
        peds.step(DT)
    return SimRecord(positions=positions, uid=uid, lane=lane, start_time=start)
