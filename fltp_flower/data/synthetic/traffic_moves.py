"""Lane changes and kerb moves of the traffic simulation (parked cars pulling out, moving cars pulling into a
free kerb slot, arriving there). A mixin of `traffic_state._Traffic`."""

from __future__ import annotations

import numpy as np

from fltp_flower.data.synthetic.bodies import VEHICLE_LENGTH
from fltp_flower.data.synthetic.traffic_params import (
    _KEY,
    DT,
    KERB_OFFSET,
    LANE_CHANGE_EVERY,
    PARK_RATE,
    PULL_OUT_RATE,
    PULL_OUT_S,
)


class _Manoeuvres:
    """Lane changes and kerb moves of `_Traffic` (arrays of length V, vehicle slots)."""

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
