"""Junctions of the road-network builder: the arms of every node, how far from the node each arm's lanes stop
(`_arm_radii`), which arms have priority, one connector lane per allowed movement (a cubic Bezier, or a keyhole
loop for a U-turn / cul-de-sac turn) with its turn, right of way and route weight, and the dead-end check.
A mixin of `roads.NetworkBuilder` (it reads the builder's nodes and roads)."""

from __future__ import annotations

import itertools

import numpy as np

from fltp_flower.data.synthetic.geometry import keyhole, wrap
from fltp_flower.data.synthetic.network import POINTS_PER_LANE, TURN_LEFT, TURN_NONE, TURN_RIGHT
from fltp_flower.data.synthetic.road_parts import (
    BULB_RADIUS,
    CLASS_RANK,
    CONNECTOR_POINTS,
    CONTROLLED_KINDS,
    SHARP_LIMIT,
    STRAIGHT_LIMIT,
    U_TURN_RADIUS,
    U_TURN_WEIGHT,
    _angle,
    _bezier,
    _Lane,
    _resample,
    curve_speed,
)


class _Junctions:
    """Arms, arm radii, priority and connectors of `NetworkBuilder` (node indices n, road indices r, ends e)."""

    # --- geometry -------------------------------------------------------------------------------------
    def _arms(self) -> list[list[tuple[int, int, np.ndarray]]]:
        """Per node: (road index, end 0=a/1=b, unit tangent from the node along the road)."""
        arms: list[list[tuple[int, int, np.ndarray]]] = [[] for _ in self._nodes]
        for r, road in enumerate(self._roads):
            arms[road.a].append((r, 0, road.curve.tangent(0.0)))
            arms[road.b].append((r, 1, -road.curve.tangent(road.curve.length)))
        return arms

    def _arm_radii(self, arms: list[list[tuple[int, int, np.ndarray]]]) -> dict[tuple[int, int], float]:
        """(road, end) -> distance (m, along the road) from the node at which the road's lanes stop."""
        w, margin = self.lane_width, self.junction_margin
        out: dict[tuple[int, int], float] = {}
        for n, node_arms in enumerate(arms):
            kind = self._nodes[n].kind
            halves = [max(self._roads[r].half_widths(w, e)) for r, e, _ in node_arms]
            for i, (r, e, u) in enumerate(node_arms):
                road = self._roads[r]
                if len(node_arms) == 1:
                    out[(r, e)] = 0.0
                elif kind == "merge":
                    ramp_u = [v for (q, _, v) in node_arms if self._roads[q].ramp]
                    beside = any(float(np.dot(u, v)) > 0.5 for v in ramp_u)  # runs along the ramp
                    out[(r, e)] = (max(halves) + 20.0) * (2.0 if road.ramp or beside else 1.0)
                elif kind == "ring":
                    out[(r, e)] = w + 3.0 if road.cls == "ring" else w / 2 + 4.0
                elif len(node_arms) == 2 and float(np.dot(node_arms[0][2], node_arms[1][2])) < -0.85:
                    out[(r, e)] = 3.0  # a joint between two roads that continue each other
                else:
                    need = margin + 2.0
                    for j, (_, _, v) in enumerate(node_arms):
                        if j == i:
                            continue
                        cos_a = float(np.clip(np.dot(u, v), -1.0, 1.0))
                        if cos_a < np.cos(np.deg2rad(165.0)):
                            continue
                        sin_a = np.sqrt(1.0 - cos_a**2)
                        need = max(need, (halves[j] + 1.0 + (halves[i] + 1.0) * cos_a) / sin_a + margin)
                    out[(r, e)] = need
        return out

    def _major(self, node_arms: list[tuple[int, int, np.ndarray]]) -> set[int]:
        """Indices of the arms with priority: the best-ranked pair of arms that continue each other (when it
        includes a top-ranked road), else the top-ranked arm alone."""

        def rank(i: int) -> tuple[int, float, int]:
            road = self._roads[node_arms[i][0]]
            return CLASS_RANK[road.cls], road.speed, road.lanes_ab + road.lanes_ba

        top = max(range(len(node_arms)), key=rank)
        pairs = [
            (i, j)
            for i, j in itertools.combinations(range(len(node_arms)), 2)
            if float(np.dot(node_arms[i][2], node_arms[j][2])) < -0.5
        ]
        if pairs:
            i, j = max(
                pairs,
                key=lambda p: (
                    min(rank(p[0]), rank(p[1])),
                    max(rank(p[0]), rank(p[1])),
                    -float(np.dot(node_arms[p[0]][2], node_arms[p[1]][2])),
                ),
            )
            if max(rank(i), rank(j))[0] == rank(top)[0]:
                return {i, j}
        return {top}

    def _connectors(
        self,
        n: int,
        node_arms: list[tuple[int, int, np.ndarray]],
        ends: dict[tuple[int, int], tuple[list[int], list[int]]],
        lanes: list[_Lane],
    ) -> None:
        node = self._nodes[n]
        kind = node.kind
        junction = len(node_arms) >= 3 and kind != "merge"
        majors = self._major(node_arms)
        signal = self._node_signal.get(n, -1)
        controlled = junction and kind in CONTROLLED_KINDS
        for i_in, (r_in, end_in, _) in enumerate(node_arms):
            incoming = ends.get((r_in, 0 if end_in == 1 else 1))  # arriving at this end
            if incoming is None:
                continue
            in_rows = incoming[1]
            road_in = self._roads[r_in]
            minor_arm = i_in not in majors
            for r_out, end_out, _ in node_arms:
                outgoing = ends.get((r_out, end_out))
                if outgoing is None:
                    continue
                out_rows = outgoing[0]
                road_out = self._roads[r_out]
                loop = None  # radius of a keyhole turn (U-turn / cul-de-sac)
                if r_out == r_in:
                    if kind == "culdesac":
                        loop = BULB_RADIUS
                    elif node.u_turn and junction and road_in.two_way:
                        loop = U_TURN_RADIUS
                    else:
                        continue
                    pairs = [(in_rows[0], out_rows[0])]
                    turn = TURN_LEFT if junction else TURN_NONE
                    weight = U_TURN_WEIGHT if junction else 1.0
                else:
                    delta = wrap(_angle(lanes[out_rows[0]].h_start) - _angle(lanes[in_rows[0]].h_end))
                    if kind == "merge" and abs(delta) > np.pi / 3:
                        continue
                    if abs(delta) > SHARP_LIMIT:
                        continue
                    turn = (
                        TURN_NONE if abs(delta) < STRAIGHT_LIMIT else (TURN_LEFT if delta > 0 else TURN_RIGHT)
                    )
                    if kind == "ring" and road_in.cls == "ring" and road_out.cls == "ring":
                        turn = TURN_NONE  # going on round the ring
                    if kind == "merge" and (road_in.ramp or road_out.ramp):
                        pairs = [(in_rows[-1], out_rows[-1])]
                    elif turn == TURN_NONE:
                        n_pairs = max(len(in_rows), len(out_rows))
                        pairs = [
                            (in_rows[min(k, len(in_rows) - 1)], out_rows[min(k, len(out_rows) - 1)])
                            for k in range(n_pairs)
                        ]
                    elif turn == TURN_LEFT:
                        pairs = [(in_rows[0], out_rows[0])]
                    else:
                        pairs = [(in_rows[-1], out_rows[-1])]
                    weight = self.turn_weights[turn] if junction else 1.0
                    if junction and road_out.minor and not road_in.minor:
                        weight *= self.minor_turn_factor
                stop = junction and ((kind == "stop" and minor_arm) or kind == "allstop")
                give_way = not stop and (
                    (junction and loop is not None)  # a U-turn gives way to everyone
                    or (junction and kind == "yield" and minor_arm)
                    or (kind == "ring" and road_in.cls != "ring")
                    or (kind == "merge" and road_in.ramp and not road_out.ramp)
                )
                for a, b in pairs:
                    p0, h0, p3, h3 = lanes[a].points[-1], lanes[a].h_end, lanes[b].points[0], lanes[b].h_start
                    if loop is None:
                        dense = _bezier(p0, h0, p3, h3, count=CONNECTOR_POINTS)
                        pts = _bezier(p0, h0, p3, h3)
                    else:
                        width = float(np.linalg.norm(p3 - p0))
                        shape = keyhole(p0, h0, width, loop, lead=1.0 if junction else 0.5)
                        dense = shape.at(np.linspace(0.0, shape.length, CONNECTOR_POINTS))[0]
                        if np.linalg.norm(dense[-1] - p3) > 1e-3:
                            raise ValueError(f"node {n}: a turning loop does not meet the opposite lane")
                        dense[0], dense[-1] = p0, p3
                        pts = _resample(dense, POINTS_PER_LANE)
                        pts[0], pts[-1] = p0, p3
                    speed = min(lanes[a].speed, lanes[b].speed, curve_speed(dense, peak=loop is not None))
                    lanes.append(
                        _Lane(
                            points=pts,
                            dense=dense,
                            speed=float(speed),
                            h_start=h0,
                            h_end=h3,
                            cls=road_out.cls,
                            node=n,
                            loop=loop is not None,
                            is_intersection=junction,
                            turn=turn if junction else TURN_NONE,
                            traffic_control=controlled,
                            signal=signal,
                            stop=stop,
                            give_way=give_way,
                            weight=weight,
                            phase=0 if not minor_arm else 1,
                            successors=[b],
                            predecessors=[a],
                        )
                    )
                    row = len(lanes) - 1
                    lanes[a].successors.append(row)
                    lanes[b].predecessors.append(row)

    def _check_dead_ends(
        self, lanes: list[_Lane], ends: dict[tuple[int, int], tuple[list[int], list[int]]]
    ) -> None:
        """Every lane that does not run into an "end" node must lead somewhere, and every lane that does not
        start at one must be entered from somewhere."""
        for (r, direction), (firsts, lasts) in ends.items():
            road = self._roads[r]
            start, stop = (road.a, road.b) if direction == 0 else (road.b, road.a)
            if self._nodes[stop].kind != "end":
                bad = [row for row in lasts if not lanes[row].successors]
                if bad:
                    raise ValueError(f"road {r} dir {direction}: lanes {bad} end without a successor")
            if self._nodes[start].kind != "end":
                bad = [row for row in firsts if not lanes[row].predecessors]
                if bad:
                    raise ValueError(f"road {r} dir {direction}: lanes {bad} start without a predecessor")
