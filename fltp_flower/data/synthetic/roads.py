"""Road networks -> lane segments (a `LaneMap`) plus the arrays the traffic simulation needs.

A network is described as nodes (junctions, merges, boundary ends) joined by straight two-way or one-way
roads. `NetworkBuilder.build` cuts each road direction into lane segments of `POINTS_PER_LANE` centerline
points (like Argoverse), adds one connector lane per allowed movement inside every junction (cubic Bezier,
`is_intersection` True, LEFT/RIGHT/NONE), and links predecessors, successors and same-direction neighbours.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from fltp_flower.data.scene import NO_LANE, LaneMap
from fltp_flower.data.synthetic.network import (
    POINTS_PER_LANE,
    SIM_POINTS,
    TURN_LEFT,
    TURN_NONE,
    TURN_RIGHT,
    RoadNetwork,
)

NODE_KINDS = ("signal", "stop", "free", "merge", "end")
STRAIGHT_LIMIT = np.deg2rad(35.0)  # |heading change| below this is a straight movement
LATERAL_ACCEL = 3.5  # m/s^2 at speed factor 1; sets the speed limit of curved connectors


@dataclass
class _Road:
    a: int
    b: int
    lanes_ab: int
    lanes_ba: int
    speed: float
    minor: bool
    ramp: bool


@dataclass
class _Lane:
    points: np.ndarray
    speed: float
    dense: np.ndarray | None = None  # finely sampled curve (connectors); None -> `points` are exact
    is_intersection: bool = False
    turn: int = TURN_NONE
    traffic_control: bool = False
    signal: int = -1
    phase: int = 0
    stop: bool = False
    weight: float = 1.0  # route-choice weight when this lane is a successor
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left: int = -1
    right: int = -1


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _angle(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def _resample(line: np.ndarray, count: int) -> np.ndarray:
    """(count, 2) points at equal arc length along the polyline (M, 2)."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    at = np.linspace(0.0, cum[-1], count)
    return np.stack([np.interp(at, cum, line[:, 0]), np.interp(at, cum, line[:, 1])], axis=1)


def _bezier(
    p0: np.ndarray, h0: np.ndarray, p3: np.ndarray, h3: np.ndarray, count: int = POINTS_PER_LANE
) -> np.ndarray:
    """(count, 2) cubic Bezier from p0 (heading h0) to p3 (heading h3), uniform in the curve parameter."""
    chord = float(np.linalg.norm(p3 - p0))
    straight = abs(float(h0[0] * h3[1] - h0[1] * h3[0])) < 1e-6 and float(np.dot(h0, h3)) > 0
    handle = chord / 3.0 if straight else 0.3 * chord
    p1, p2 = p0 + handle * h0, p3 - handle * h3
    t = np.linspace(0.0, 1.0, count)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


class NetworkBuilder:
    """Collects nodes and roads, then `build()` produces the `RoadNetwork`."""

    def __init__(
        self,
        city: str,
        lane_id_base: int,
        lane_width: float = 3.5,
        segment_length: float = 18.0,
        turn_weights: tuple[float, float, float] = (1.0, 0.5, 0.5),
        minor_turn_factor: float = 1.0,
        junction_margin: float = 7.0,
    ) -> None:
        self.city, self.lane_id_base, self.lane_width = city, lane_id_base, lane_width
        self.segment_length, self.turn_weights = segment_length, turn_weights
        self.minor_turn_factor, self.junction_margin = minor_turn_factor, junction_margin
        self._nodes: list[tuple[np.ndarray, str]] = []
        self._roads: list[_Road] = []
        self._signals: list[tuple[float, float, float]] = []
        self._node_signal: dict[int, int] = {}

    def node(
        self, x: float, y: float, kind: str = "signal", timing: tuple[float, float, float] = (60.0, 0.0, 0.5)
    ) -> int:
        """Add a node; `timing` = (cycle s, offset s, phase-0 share) for kind "signal". Returns its index."""
        if kind not in NODE_KINDS:
            raise ValueError(f"unknown node kind {kind!r}")
        self._nodes.append((np.array([x, y], dtype=np.float64), kind))
        if kind == "signal":
            self._node_signal[len(self._nodes) - 1] = len(self._signals)
            self._signals.append(timing)
        return len(self._nodes) - 1

    def road(
        self,
        a: int,
        b: int,
        lanes: tuple[int, int] = (2, 2),
        speed: float = 12.5,
        minor: bool = False,
        ramp: bool = False,
    ) -> None:
        """Add a straight road a -> b with `lanes` = (lanes a->b, lanes b->a); 0 makes it one-way."""
        self._roads.append(_Road(a, b, lanes[0], lanes[1], speed, minor, ramp))

    # --- geometry -------------------------------------------------------------------------------
    def _arms(self) -> list[list[tuple[int, int, np.ndarray]]]:
        """Per node: (road index, end 0=a/1=b, unit vector from the node along the road)."""
        arms: list[list[tuple[int, int, np.ndarray]]] = [[] for _ in self._nodes]
        for r, road in enumerate(self._roads):
            u = _unit(self._nodes[road.b][0] - self._nodes[road.a][0])
            arms[road.a].append((r, 0, u))
            arms[road.b].append((r, 1, -u))
        return arms

    def _radius(self, arms: list[list[tuple[int, int, np.ndarray]]]) -> np.ndarray:
        radius = np.zeros(len(self._nodes))
        for n, node_arms in enumerate(arms):
            if len(node_arms) < 2:
                continue
            half = max(
                max(self._roads[r].lanes_ab, self._roads[r].lanes_ba) * self.lane_width
                for r, _, _ in node_arms
            )
            radius[n] = half + (20.0 if self._nodes[n][1] == "merge" else self.junction_margin)
        return radius

    def build(self, sidewalks: list[tuple[tuple[float, float], tuple[float, float]]] = ()) -> RoadNetwork:
        arms = self._arms()
        radius = self._radius(arms)
        lanes: list[_Lane] = []
        # (road, direction 0=a->b / 1=b->a) -> (first segment rows, last segment rows), inner -> outer
        ends: dict[tuple[int, int], tuple[list[int], list[int]]] = {}
        for r, road in enumerate(self._roads):
            for direction, n_lanes in ((0, road.lanes_ab), (1, road.lanes_ba)):
                if n_lanes:
                    ends[(r, direction)] = self._road_lanes(r, direction, n_lanes, radius, lanes)
        for n, node_arms in enumerate(arms):
            if len(node_arms) >= 2:
                self._connectors(n, node_arms, ends, lanes)
        return self._finish(lanes, sidewalks)

    def _arm_radius(self, node: int, road: _Road, radius: np.ndarray) -> float:
        return float(radius[node]) * (2.0 if road.ramp and self._nodes[node][1] == "merge" else 1.0)

    def _road_lanes(
        self, r: int, direction: int, n_lanes: int, radius: np.ndarray, lanes: list[_Lane]
    ) -> tuple[list[int], list[int]]:
        road = self._roads[r]
        start_node, end_node = (road.a, road.b) if direction == 0 else (road.b, road.a)
        p_start, p_end = self._nodes[start_node][0], self._nodes[end_node][0]
        u = _unit(p_end - p_start)
        right = np.array([u[1], -u[0]])
        two_way = road.lanes_ab > 0 and road.lanes_ba > 0
        r0, r1 = self._arm_radius(start_node, road, radius), self._arm_radius(end_node, road, radius)
        length = float(np.linalg.norm(p_end - p_start)) - r0 - r1
        n_seg = max(1, round(length / self.segment_length))
        firsts, lasts = [], []
        for k in range(n_lanes):
            offset = (k + 0.5) * self.lane_width if two_way else (k - (n_lanes - 1) / 2) * self.lane_width
            a0 = p_start + u * r0 + right * offset
            rows = []
            for s in range(n_seg):
                t = np.linspace(s / n_seg, (s + 1) / n_seg, POINTS_PER_LANE)[:, None]
                lanes.append(_Lane(points=a0 + u * (t * length), speed=road.speed))
                rows.append(len(lanes) - 1)
            for prev, nxt in itertools.pairwise(rows):
                lanes[prev].successors.append(nxt)
                lanes[nxt].predecessors.append(prev)
            firsts.append(rows[0])
            lasts.append(rows[-1])
            if k > 0:  # same-direction neighbours, segment by segment (inner lane is on the left)
                for s in range(n_seg):
                    inner, outer = rows[s] - n_seg, rows[s]
                    lanes[inner].right, lanes[outer].left = outer, inner
        return firsts, lasts

    def _connectors(
        self,
        n: int,
        node_arms: list[tuple[int, int, np.ndarray]],
        ends: dict[tuple[int, int], tuple[list[int], list[int]]],
        lanes: list[_Lane],
    ) -> None:
        kind = self._nodes[n][1]
        junction = len(node_arms) >= 3 and kind != "merge"
        major = max(node_arms, key=lambda arm: self._roads[arm[0]].speed)[2]
        for r_in, end_in, u_in in node_arms:
            incoming = ends.get((r_in, 0 if end_in == 1 else 1))  # arriving at this end
            if incoming is None:
                continue
            in_rows = incoming[1]
            minor_arm = abs(float(np.dot(u_in, major))) < np.cos(np.pi / 4)
            for r_out, end_out, u_out in node_arms:
                outgoing = ends.get((r_out, end_out))
                if r_out == r_in or outgoing is None:
                    continue
                out_rows = outgoing[0]
                delta = float(np.angle(np.exp(1j * (_angle(u_out) - _angle(-u_in)))))
                if kind == "merge" and abs(delta) > np.pi / 3:
                    continue
                turn = TURN_NONE if abs(delta) < STRAIGHT_LIMIT else (TURN_LEFT if delta > 0 else TURN_RIGHT)
                if kind == "merge" and (self._roads[r_in].ramp or self._roads[r_out].ramp):
                    pairs = [(in_rows[-1], out_rows[-1])]
                elif turn == TURN_NONE:
                    pairs = [(row, out_rows[min(k, len(out_rows) - 1)]) for k, row in enumerate(in_rows)]
                elif turn == TURN_LEFT:
                    pairs = [(in_rows[0], out_rows[0])]
                else:
                    pairs = [(in_rows[-1], out_rows[-1])]
                weight = self.turn_weights[turn] if junction else 1.0
                if junction and self._roads[r_out].minor and not self._roads[r_in].minor:
                    weight *= self.minor_turn_factor
                signal = self._node_signal.get(n, -1)
                stop = kind == "stop" and minor_arm
                for a, b in pairs:
                    anchors = (lanes[a].points[-1], -u_in, lanes[b].points[0], u_out)
                    pts, dense = _bezier(*anchors), _bezier(*anchors, count=400)
                    arc = float(np.linalg.norm(np.diff(dense, axis=0), axis=1).sum())
                    curve_speed = np.sqrt(LATERAL_ACCEL * arc / abs(delta)) if abs(delta) > 0.05 else np.inf
                    lanes.append(
                        _Lane(
                            points=pts,
                            dense=dense,
                            speed=float(min(lanes[a].speed, lanes[b].speed, curve_speed)),
                            is_intersection=junction,
                            turn=turn if junction else TURN_NONE,
                            traffic_control=signal >= 0 or stop,
                            signal=signal,
                            stop=stop,
                            weight=weight,
                            phase=0 if not minor_arm else 1,
                            successors=[b],
                            predecessors=[a],
                        )
                    )
                    row = len(lanes) - 1
                    lanes[a].successors.append(row)
                    lanes[b].predecessors.append(row)

    def _finish(self, lanes: list[_Lane], sidewalks) -> RoadNetwork:
        count = len(lanes)
        ids = self.lane_id_base + np.arange(count, dtype=np.int64)
        points = np.stack(
            [_resample(lane.points if lane.dense is None else lane.dense, SIM_POINTS) for lane in lanes]
        )
        length = np.linalg.norm(np.diff(points, axis=1), axis=2).sum(1)
        width = max(1, max(len(lane.successors) for lane in lanes))
        succ = np.full((count, width), -1, dtype=np.int64)
        cumprob = np.ones((count, width))
        for i, lane in enumerate(lanes):
            if lane.successors:
                succ[i, : len(lane.successors)] = lane.successors
                w = np.array([lanes[s].weight for s in lane.successors])
                cumprob[i, : len(w)] = np.cumsum(w) / w.sum()
        left = np.array([lane.left for lane in lanes], dtype=np.int64)
        right = np.array([lane.right for lane in lanes], dtype=np.int64)
        lane_map = LaneMap(
            lane_ids=ids,
            centerlines=tuple(lane.points for lane in lanes),
            is_intersection=np.array([lane.is_intersection for lane in lanes], dtype=bool),
            turn_direction=np.array([lane.turn for lane in lanes], dtype=np.int8),
            has_traffic_control=np.array([lane.traffic_control for lane in lanes], dtype=bool),
            left_neighbor=np.where(left >= 0, ids[left], NO_LANE),
            right_neighbor=np.where(right >= 0, ids[right], NO_LANE),
            predecessors=tuple(tuple(int(ids[p]) for p in lane.predecessors) for lane in lanes),
            successors=tuple(tuple(int(ids[s]) for s in lane.successors) for lane in lanes),
        )
        timing = np.array(self._signals, dtype=np.float64).reshape(-1, 3)
        return RoadNetwork(
            city=self.city,
            lanes=lane_map,
            points=points,
            spacing=length / (SIM_POINTS - 1),
            length=length,
            speed_limit=np.array([lane.speed for lane in lanes]),
            successor_rows=succ,
            successor_cumprob=cumprob,
            left_row=left,
            right_row=right,
            signal_node=np.array([lane.signal for lane in lanes], dtype=np.int64),
            signal_phase=np.array([lane.phase for lane in lanes], dtype=np.int8),
            stop_controlled=np.array([lane.stop for lane in lanes], dtype=bool),
            entry_rows=np.array([i for i, lane in enumerate(lanes) if not lane.predecessors], dtype=np.int64),
            signal_cycle=timing[:, 0].copy(),
            signal_offset=timing[:, 1].copy(),
            signal_split=timing[:, 2].copy(),
            sidewalks=np.array(sidewalks, dtype=np.float64).reshape(-1, 2, 2),
        )
