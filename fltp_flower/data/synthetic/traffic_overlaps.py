"""The traffic simulation's no-overlap guarantee: after every step every body that would overlap another is put
back where it stood (`_NoOverlap._guarantee`), and the start leaves out a vehicle of any overlapping pair.
A mixin of `traffic_state._Traffic` (it reads and restores that state)."""

from __future__ import annotations

import numpy as np

from fltp_flower.data.synthetic.bodies import overlapping
from fltp_flower.data.synthetic.pedestrians import Pedestrians


class UnresolvedOverlap(RuntimeError):
    """The no-overlap guarantee met an overlap that putting bodies back cannot remove (a simulator bug)."""


class _NoOverlap:
    """Overlap keys, the start's leave-out and the put-back of `_Traffic` (V vehicle slots, Q pedestrians)."""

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
