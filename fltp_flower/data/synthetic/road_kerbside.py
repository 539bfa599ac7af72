"""The kerbside of the road-network builder: crosswalks over the arms of junctions that have them, kerb parking
slots beside the outer lanes, and sidewalks beyond the road edges, each kept clear of every lane centerline.
A mixin of `roads.NetworkBuilder` (it reads the builder's nodes and roads)."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

from fltp_flower.data.synthetic.geometry import Curve, left_normal, segment_distance
from fltp_flower.data.synthetic.road_parts import (
    CROSSWALK_IN,
    CROSSWALK_OVERHANG,
    KERB_CLEAR,
    KERB_GAP,
    KERB_SPACING,
    LANE_CLEARANCE,
    SIDEWALK_GAP,
    _angle,
)


class _Kerbside:
    """Crosswalks, kerb slots and sidewalks of `NetworkBuilder`."""

    # --- kerb, crosswalks, sidewalks ----------------------------------------------------------------------
    def _has_crosswalks(self, n: int, n_arms: int) -> bool:
        node = self._nodes[n]
        if n_arms < 3 or node.kind in ("merge", "ring"):
            return False
        return node.kind in self.crosswalk_kinds if node.crosswalks is None else node.crosswalks

    def _arm_curve(self, r: int, e: int) -> Curve:
        """The road's centerline running away from its end e."""
        curve = self._roads[r].curve
        return curve if e == 0 else curve.reversed()

    def _crosswalks(self, arms, radii) -> tuple[list[np.ndarray], dict[tuple[int, int], float]]:
        """A straight crossing over every arm of the junctions that have them, CROSSWALK_IN m past the stop
        line, kerb to kerb plus CROSSWALK_OVERHANG m; returns them and (road, end) -> station (m from node)."""
        w = self.lane_width
        out, stations = [], {}
        for n, node_arms in enumerate(arms):
            if not self._has_crosswalks(n, len(node_arms)):
                continue
            for r, e, _ in node_arms:
                d = radii[(r, e)] - CROSSWALK_IN
                left, right = self._roads[r].half_widths(w, e)
                p, t = self._arm_curve(r, e).at(d)
                nrm = left_normal(t)[0]
                out.append(
                    np.array(
                        [p[0] + nrm * (left + CROSSWALK_OVERHANG), p[0] - nrm * (right + CROSSWALK_OVERHANG)]
                    )
                )
                stations[(r, e)] = d
        return out, stations

    def _kerb_slots(self, net, outer, radii, node_radius, crosswalks, tree) -> tuple[np.ndarray, ...]:
        """Parking slots beside the outer lane of roads with parking, KERB_SPACING m apart along the kerb."""
        w = self.lane_width
        slot_xy, slot_h, slot_lane, slot_s = [], [], [], []
        for (r, direction), rows in outer.items():
            road = self._roads[r]
            if not road.parking or not road.two_way:
                continue
            curve = road.curve if direction == 0 else road.curve.reversed()
            n_lanes = road.lanes_ab if direction == 0 else road.lanes_ba
            lane_off = (n_lanes - 0.5) * w
            r0, r1 = radii[(r, direction)], radii[(r, 1 - direction)]
            s = np.linspace(r0, curve.length - r1, max(8, int((curve.length - r0 - r1) / 0.25)))
            pts, tan = curve.at(s)
            nrm = left_normal(tan)
            lane_line = pts - nrm * lane_off
            kerb_line = pts - nrm * (lane_off + w / 2 + KERB_GAP)
            cum_lane = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane_line, axis=0), axis=1))])
            cum_kerb = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(kerb_line, axis=0), axis=1))])
            edges = np.linspace(r0, curve.length - r1, len(rows) + 1)
            n_slots = int(cum_kerb[-1] // KERB_SPACING)
            at = (np.arange(n_slots) + 0.5) * KERB_SPACING + 0.5 * (cum_kerb[-1] - n_slots * KERB_SPACING)
            i = np.clip(np.searchsorted(cum_kerb, at), 1, len(s) - 1)
            f = (at - cum_kerb[i - 1]) / np.maximum(cum_kerb[i] - cum_kerb[i - 1], 1e-12)
            s_c = s[i - 1] + f * (s[i] - s[i - 1])
            seg = np.clip(np.searchsorted(edges, s_c) - 1, 0, len(rows) - 1)
            lane_at = np.interp(s_c, s, cum_lane)
            lane_0, lane_1 = np.interp(edges[seg], s, cum_lane), np.interp(edges[seg + 1], s, cum_lane)
            row = np.asarray(rows, dtype=np.int64)[seg]
            p, t = curve.at(s_c)
            slot_xy.append(p - left_normal(t) * (lane_off + w / 2 + KERB_GAP))
            slot_h.append(np.arctan2(t[:, 1], t[:, 0]))
            slot_lane.append(row)
            slot_s.append((lane_at - lane_0) / np.maximum(lane_1 - lane_0, 1e-9) * net.length[row])
        if not slot_xy:
            return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0)
        xy, heading = np.concatenate(slot_xy), np.concatenate(slot_h)
        slot_lane, slot_s = np.concatenate(slot_lane), np.concatenate(slot_s)
        keep = tree.query(xy)[0] >= LANE_CLEARANCE
        node_xy = np.array([nd.xy for nd in self._nodes])
        d_node = np.linalg.norm(xy[:, None, :] - node_xy[None], axis=2) - node_radius[None]
        keep &= (d_node >= KERB_CLEAR).all(1)
        for cw in crosswalks:
            keep &= segment_distance(xy, cw[0], cw[1]) >= KERB_CLEAR
        idx = np.flatnonzero(keep)
        close = cKDTree(xy[idx]).query_pairs(KERB_SPACING - 0.5, output_type="ndarray")
        drop = np.zeros(len(idx), bool)
        for i, j in close[np.argsort(close[:, 1])] if len(close) else ():  # slots of roads side by side
            if not drop[i]:
                drop[j] = True
        idx = idx[~drop]
        return np.column_stack([xy[idx], heading[idx]]), slot_lane[idx], slot_s[idx]

    def _sidewalks(self, arms, radii, stations, tree) -> list[np.ndarray]:
        """Chains of short straight segments SIDEWALK_GAP m beyond the road edges, ending at the crosswalks (or
        at the junction areas), joined around junction corners; any piece too near a lane is left out."""
        w = self.lane_width
        pieces: list[np.ndarray] = []
        corner: dict[tuple[int, int, int, int], np.ndarray] = {}  # (node, road, end, side +1 left/-1 right)
        for r, road in enumerate(self._roads):
            if not road.sidewalk:
                continue
            curve = road.curve
            left, right = road.half_widths(w, 0)
            ends_s = []
            for e, node in ((0, road.a), (1, road.b)):
                if (r, e) in stations:
                    ends_s.append(stations[(r, e)])
                elif self._nodes[node].kind == "end":
                    ends_s.append(0.0)
                else:
                    ends_s.append(radii[(r, e)])
            s0, s1 = ends_s[0], curve.length - ends_s[1]
            if s1 - s0 < 2.0:
                continue
            turn = curve.sub(s0, s1).max_turn()
            count = max(int(np.ceil((s1 - s0) / 25.0)), int(np.ceil(np.rad2deg(turn) / 6.0)), 1)
            at = np.linspace(s0, s1, count + 1)
            for side, lateral in ((1, left + SIDEWALK_GAP), (-1, right + SIDEWALK_GAP)):
                pts = curve.offset(at, -side * lateral)
                pieces.extend(np.array([p, q]) for p, q in itertools.pairwise(pts))
                corner[(road.a, r, 0, side)] = pts[0]
                corner[(road.b, r, 1, -side)] = pts[-1]  # looking away from b, a->b's left is the right
        for n, node_arms in enumerate(arms):
            if len(node_arms) < 2 or self._nodes[n].kind in ("ring", "merge", "end"):
                continue
            order = sorted(node_arms, key=lambda arm: _angle(arm[2]))
            for (ra, ea, _), (rb, eb, _) in zip(order, order[1:] + order[:1]):
                pa, pb = corner.get((n, ra, ea, 1)), corner.get((n, rb, eb, -1))
                if pa is None or pb is None or (ra, ea) == (rb, eb):
                    continue
                if np.linalg.norm(pb - pa) >= 3.0:
                    pieces.append(np.array([pa, pb]))
        out = []
        for seg in pieces:
            length = float(np.linalg.norm(seg[1] - seg[0]))
            t = np.linspace(0.0, 1.0, max(2, int(length / 0.5) + 1))[:, None]
            if tree.query(seg[0] + t * (seg[1] - seg[0]))[0].min() >= LANE_CLEARANCE:
                out.append(seg)
        return out
