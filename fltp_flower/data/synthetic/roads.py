"""Road networks -> lane segments (a `LaneMap`) plus the arrays the traffic simulation needs.

A network is described as nodes (junctions, merges, roundabout ring nodes, cul-de-sac ends, boundary ends)
joined by two-way or one-way roads whose centerline is a straight line, a circular bend, a smooth polyline
through waypoints (`via`, circular fillets) or any `Curve`. `NetworkBuilder.build` cuts each road direction
into lane segments of `POINTS_PER_LANE` centerline points (like Argoverse), equal in arc length, offset along
the road's normal; adds one connector lane per allowed movement inside every junction (a cubic Bezier joining
the lanes tangentially, or a keyhole loop for a U-turn / cul-de-sac turn), `is_intersection` True,
LEFT/RIGHT/NONE); links predecessors, successors and same-direction neighbours; and lays out kerb parking
slots, crosswalks and sidewalks.

Junction areas: every arm of a junction stops its lanes at its own distance from the node (`_arm_radii`),
far enough that the lanes of neighbouring arms (and the crosswalks) do not overlap at any angle.
Right of way: connectors entered from a stop sign are `stop_controlled` (minor arms of "stop" nodes, every
arm of "allstop" nodes), from a give-way line (roundabout entries, minor arms of "yield" nodes, ramp merges,
U-turns) `yield_controlled`; the others have priority (signals: by phase). `has_traffic_control` is True on
every connector of a junction with signals, stop or give-way signs or a roundabout, False at uncontrolled
("free") junctions, merges and cul-de-sac loops.

Files: `road_parts` (node kinds, road classes, constants, the builder's records, curve helpers), `road_junctions`
(arm radii, priority, connectors), `road_kerbside` (crosswalks, kerb slots, sidewalks); this module describes a
network (`NetworkBuilder.node` / `road` / `roundabout`) and builds it (road lanes, the `RoadNetwork` arrays).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
from scipy.spatial import cKDTree

from fltp_flower.data.scene import NO_LANE, LaneMap
from fltp_flower.data.synthetic.geometry import Curve, left_normal
from fltp_flower.data.synthetic.network import POINTS_PER_LANE, SIM_POINTS, RoadNetwork
from fltp_flower.data.synthetic.road_junctions import _Junctions
from fltp_flower.data.synthetic.road_kerbside import _Kerbside
from fltp_flower.data.synthetic.road_parts import (
    BULB_RADIUS,
    DEFAULT_SPEEDS,
    NODE_KINDS,
    ROAD_CLASSES,
    NetworkLayout,
    _Lane,
    _Node,
    _resample,
    _Road,
    _snap,
    curve_speed,
)


class NetworkBuilder(_Junctions, _Kerbside):
    """Collects nodes and roads, then `build()` produces the `RoadNetwork` (and `layout` for plots)."""
    def __init__(
        self,
        city: str,
        lane_id_base: int,
        lane_width: float = 3.5,
        segment_length: float = 18.0,
        turn_weights: tuple[float, float, float] = (1.0, 0.5, 0.5),
        minor_turn_factor: float = 1.0,
        junction_margin: float = 7.0,
        class_speeds: dict[str, float] | None = None,
        parking_classes: tuple[str, ...] = ("residential", "collector"),
        sidewalk_classes: tuple[str, ...] = (),
        crosswalk_kinds: tuple[str, ...] = (),
    ) -> None:
        self.city, self.lane_id_base, self.lane_width = city, lane_id_base, lane_width
        self.segment_length, self.turn_weights = segment_length, turn_weights
        self.minor_turn_factor, self.junction_margin = minor_turn_factor, junction_margin
        self.class_speeds = {**DEFAULT_SPEEDS, **(class_speeds or {})}
        self.parking_classes, self.sidewalk_classes = parking_classes, sidewalk_classes
        self.crosswalk_kinds = crosswalk_kinds
        self._nodes: list[_Node] = []
        self._roads: list[_Road] = []
        self._signals: list[tuple[float, float, float]] = []
        self._node_signal: dict[int, int] = {}
        self.layout: NetworkLayout | None = None

    # --- description --------------------------------------------------------------------------------
    def node(
        self,
        x: float,
        y: float,
        kind: str = "signal",
        timing: tuple[float, float, float] = (60.0, 0.0, 0.5),
        u_turn: bool = False,
        crosswalks: bool | None = None,
    ) -> int:
        """Add a node; `timing` = (cycle s, offset s, phase-0 share) for kind "signal"; `u_turn` allows a rare
        U-turn on every two-way arm; `crosswalks` overrides the builder's `crosswalk_kinds`. Returns its index."""
        if kind not in NODE_KINDS:
            raise ValueError(f"unknown node kind {kind!r}")
        self._nodes.append(_Node(np.array([x, y], dtype=np.float64), kind, u_turn, crosswalks))
        if kind == "signal":
            self._node_signal[len(self._nodes) - 1] = len(self._signals)
            self._signals.append(timing)
        return len(self._nodes) - 1

    def xy(self, n: int) -> np.ndarray:
        return self._nodes[n].xy.copy()

    def road(
        self,
        a: int,
        b: int,
        lanes: tuple[int, int] = (2, 2),
        speed: float | None = None,
        minor: bool | None = None,
        ramp: bool | None = None,
        cls: str = "collector",
        via: list[tuple[float, float]] | None = None,
        radius: float = 60.0,
        bend: float = 0.0,
        curve: Curve | None = None,
        parking: bool | None = None,
        sidewalk: bool | None = None,
    ) -> int:
        """Add a road a -> b with `lanes` = (lanes a->b, lanes b->a); 0 makes it one-way. The centerline is
        straight, or bends by `bend` rad (a circular arc, + to the left), or passes the waypoints `via`
        (corners rounded with arcs of up to `radius` m), or is `curve` (which must run from a to b).
        `speed` defaults to the class's; parking / sidewalks default from the builder's class lists."""
        if cls not in ROAD_CLASSES:
            raise ValueError(f"unknown road class {cls!r}")
        pa, pb = self._nodes[a].xy, self._nodes[b].xy
        if curve is None:
            if via:
                curve = Curve.through([pa, *via, pb], radius)
            else:
                curve = Curve.arc(pa, pb, bend)
        if (
            np.linalg.norm(curve.point(0.0) - pa) > 1e-6
            or np.linalg.norm(curve.point(curve.length) - pb) > 1e-6
        ):
            raise ValueError("road curve does not join its nodes")
        self._roads.append(
            _Road(
                a,
                b,
                lanes[0],
                lanes[1],
                float(self.class_speeds[cls] if speed is None else speed),
                cls == "residential" if minor is None else minor,
                cls == "ramp" if ramp is None else ramp,
                cls,
                curve,
                cls in self.parking_classes if parking is None else parking,
                cls in self.sidewalk_classes if sidewalk is None else sidewalk,
            )
        )
        return len(self._roads) - 1

    def roundabout(
        self, cx: float, cy: float, radius: float, arm_angles: list[float], speed: float | None = None
    ) -> list[int]:
        """A one-way (counter-clockwise), one-lane ring of `radius` m around (cx, cy) with a ring node at each
        polar angle in `arm_angles` (degrees); returns the ring nodes, to which the approach roads attach."""
        angles = sorted(np.deg2rad(a) for a in arm_angles)
        centre = np.array([cx, cy], dtype=np.float64)
        nodes = [self.node(*(centre + radius * np.array([np.cos(a), np.sin(a)])), "ring") for a in angles]
        for k, a0 in enumerate(angles):
            a1 = angles[(k + 1) % len(angles)] + (2 * np.pi if k + 1 == len(angles) else 0.0)
            ring = Curve.circle(centre, radius, a0, a1)
            ring = _snap(ring, self._nodes[nodes[k]].xy, self._nodes[nodes[(k + 1) % len(nodes)]].xy)
            self.road(nodes[k], nodes[(k + 1) % len(nodes)], (1, 0), speed=speed, cls="ring", curve=ring)
        return nodes

    def build(self, sidewalks: list[tuple[tuple[float, float], tuple[float, float]]] = ()) -> RoadNetwork:
        arms = self._arms()
        radii = self._arm_radii(arms)
        lanes: list[_Lane] = []
        # (road, direction 0=a->b / 1=b->a) -> (first segment rows, last segment rows), inner -> outer
        ends: dict[tuple[int, int], tuple[list[int], list[int]]] = {}
        outer: dict[tuple[int, int], list[int]] = {}  # (road, direction) -> outer lane rows in order
        for r, road in enumerate(self._roads):
            for direction, n_lanes in ((0, road.lanes_ab), (1, road.lanes_ba)):
                if n_lanes:
                    ends[(r, direction)], outer[(r, direction)] = self._road_lanes(
                        r, direction, n_lanes, radii, lanes
                    )
        for n, node_arms in enumerate(arms):
            if len(node_arms) >= 2 or self._nodes[n].kind == "culdesac":
                self._connectors(n, node_arms, ends, lanes)
        self._check_dead_ends(lanes, ends)
        node_radius = np.zeros(len(self._nodes))
        for n, node_arms in enumerate(arms):
            for r, e, _ in node_arms:
                node_radius[n] = max(node_radius[n], radii[(r, e)])
            if self._nodes[n].kind == "culdesac":
                node_radius[n] = 2 * BULB_RADIUS + 2.0
        net = self._finish(lanes)
        crosswalks, stations = self._crosswalks(arms, radii)
        tree = cKDTree(net.points.reshape(-1, 2))
        kerb = self._kerb_slots(net, outer, radii, node_radius, crosswalks, tree)
        walks = self._sidewalks(arms, radii, stations, tree)
        walks += [np.asarray(s, dtype=np.float64) for s in sidewalks]
        self.layout = NetworkLayout(
            lane_class=np.array(["connector" if lane.road < 0 else lane.cls for lane in lanes]),
            lane_road=np.array([lane.road for lane in lanes], dtype=np.int64),
            lane_node=np.array([lane.node for lane in lanes], dtype=np.int64),
            lane_loop=np.array([lane.loop for lane in lanes], dtype=bool),
            node_xy=np.array([nd.xy for nd in self._nodes]).reshape(-1, 2),
            node_kind=np.array([nd.kind for nd in self._nodes]),
            node_radius=node_radius,
            road_class=np.array([road.cls for road in self._roads]),
            road_curve=tuple(road.curve for road in self._roads),
        )
        return dataclasses.replace(
            net,
            sidewalks=np.array(walks, dtype=np.float64).reshape(-1, 2, 2),
            kerb_slots=kerb[0],
            kerb_lane=kerb[1],
            kerb_s=kerb[2],
            crosswalks=np.array(crosswalks, dtype=np.float64).reshape(-1, 2, 2),
        )

    def _road_lanes(
        self, r: int, direction: int, n_lanes: int, radii: dict[tuple[int, int], float], lanes: list[_Lane]
    ) -> tuple[tuple[list[int], list[int]], list[int]]:
        road = self._roads[r]
        curve = road.curve if direction == 0 else road.curve.reversed()
        r0 = radii[(r, direction)]
        r1 = radii[(r, 1 - direction)]
        length = curve.length - r0 - r1
        if length < 4.0:
            raise ValueError(f"road {r} ({road.cls}) is too short for its junctions: {length:.1f} m of lanes")
        n_seg = max(1, round(length / self.segment_length))
        edges = np.linspace(r0, r0 + length, n_seg + 1)
        curved = curve.sub(r0, r0 + length).max_turn() > 1e-6
        firsts, lasts, outer_rows = [], [], []
        at = np.linspace(edges[:-1], edges[1:], POINTS_PER_LANE, axis=1)  # (n_seg, P)
        base, tan = curve.at(at.ravel())
        base, tan = base.reshape(n_seg, POINTS_PER_LANE, 2), tan.reshape(n_seg, POINTS_PER_LANE, 2)
        if curved:
            dense_base, dense_tan = curve.at(np.linspace(edges[:-1], edges[1:], 129, axis=1).ravel())
            dense_base, dense_nrm = (
                dense_base.reshape(n_seg, 129, 2),
                left_normal(dense_tan).reshape(n_seg, 129, 2),
            )
        nrm = left_normal(tan)
        for k in range(n_lanes):
            offset = (
                (k + 0.5) * self.lane_width if road.two_way else (k - (n_lanes - 1) / 2) * self.lane_width
            )
            rows = []
            for s in range(n_seg):
                pts = base[s] - nrm[s] * offset
                dense = dense_base[s] - dense_nrm[s] * offset if curved else None
                speed = road.speed if dense is None else min(road.speed, curve_speed(dense, peak=True))
                lanes.append(
                    _Lane(
                        points=pts,
                        speed=speed,
                        h_start=tan[s, 0],
                        h_end=tan[s, -1],
                        cls=road.cls,
                        dense=dense,
                        road=r,
                    )
                )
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
            outer_rows = rows
        return (firsts, lasts), outer_rows

    # --- arrays -----------------------------------------------------------------------------------------
    def _finish(self, lanes: list[_Lane]) -> RoadNetwork:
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
            sidewalks=np.zeros((0, 2, 2)),
            yield_controlled=np.array([lane.give_way for lane in lanes], dtype=bool),
            kerb_slots=np.zeros((0, 3)),
            kerb_lane=np.zeros(0, dtype=np.int64),
            kerb_s=np.zeros(0),
            crosswalks=np.zeros((0, 2, 2)),
        )
