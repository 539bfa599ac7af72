"""Queries of the traffic simulation on lanes: every moving vehicle as sorted route entries (on its lane and
projected onto its next two), the first entry on a lane, conflict-zone occupancy and time to arrival, the
stop line for zones and crosswalks, and whether a pedestrian may cross. A mixin of `traffic_state._Traffic`."""

from __future__ import annotations

import numpy as np

from fltp_flower.data.synthetic.bodies import VEHICLE_LENGTH
from fltp_flower.data.synthetic.traffic_params import _KEY, DEADLOCK_S, DT, HALF, ZONE_MARGIN


class _RouteQueries:
    """Route entries, zone state and yield gaps of `_Traffic` (arrays of length V, vehicle slots)."""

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
