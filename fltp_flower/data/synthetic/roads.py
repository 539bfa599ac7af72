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
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from fltp_flower.data.scene import NO_LANE, LaneMap
from fltp_flower.data.synthetic.geometry import Curve, keyhole, left_normal, segment_distance, wrap
from fltp_flower.data.synthetic.network import (
    POINTS_PER_LANE,
    SIM_POINTS,
    TURN_LEFT,
    TURN_NONE,
    TURN_RIGHT,
    RoadNetwork,
)

# signal: traffic lights; stop: minor arms stop (two-way stop); allstop: every arm stops; yield: minor arms
# give way; free: uncontrolled; merge: ramp merge / diverge (not a junction); ring: a roundabout ring node
# (entries give way to the ring); culdesac: a dead end with a turning bulb; end: where the city ends.
NODE_KINDS = ("signal", "stop", "allstop", "yield", "free", "merge", "ring", "culdesac", "end")
CONTROLLED_KINDS = ("signal", "stop", "allstop", "yield", "ring")
ROAD_CLASSES = ("arterial", "collector", "residential", "ramp", "ring")
CLASS_RANK = {"ring": 5, "arterial": 4, "collector": 3, "residential": 2, "ramp": 1}
DEFAULT_SPEEDS = {"arterial": 15.0, "collector": 12.5, "residential": 8.9, "ramp": 16.0, "ring": 8.5}
STRAIGHT_LIMIT = np.deg2rad(35.0)  # |heading change| below this is a straight movement
SHARP_LIMIT = np.deg2rad(125.0)  # turns sharper than this (into an acute corner) are not allowed
LATERAL_ACCEL = 3.5  # m/s^2 at speed factor 1; sets the speed limit of curved connectors
U_TURN_WEIGHT = 0.03  # route-choice weight of a U-turn (others: `turn_weights`)
U_TURN_RADIUS = 6.0  # m, radius of the loop of a U-turn inside a junction
BULB_RADIUS = 8.0  # m, radius of a cul-de-sac's turning loop
KERB_GAP = 1.1  # m from the lane edge to a parked car's centre line
KERB_SPACING = 7.0  # m between parking slots along the kerb
KERB_CLEAR = 12.0  # m kept free of parking around junction areas and crosswalks
SIDEWALK_GAP = 3.0  # m from the road edge to the sidewalk (beyond parked cars)
CROSSWALK_IN = 2.5  # m from the stop line (lane end) into the junction to the middle of the crosswalk
CROSSWALK_OVERHANG = 1.0  # m a crosswalk reaches beyond each kerb
LANE_CLEARANCE = 2.5  # m, sidewalks and kerb slots keep at least this from every lane centerline
CONNECTOR_POINTS = 400  # samples of a connector curve before resampling


@dataclass
class _Node:
    xy: np.ndarray
    kind: str
    u_turn: bool
    crosswalks: bool | None


@dataclass
class _Road:
    a: int
    b: int
    lanes_ab: int
    lanes_ba: int
    speed: float
    minor: bool
    ramp: bool
    cls: str
    curve: Curve
    parking: bool
    sidewalk: bool

    @property
    def two_way(self) -> bool:
        return self.lanes_ab > 0 and self.lanes_ba > 0

    def half_widths(self, lane_width: float, end: int) -> tuple[float, float]:
        """(left, right) half-width (m) of the road looking away from its end `end` (0 = a, 1 = b)."""
        if self.two_way:
            right_ab, left_ab = self.lanes_ab * lane_width, self.lanes_ba * lane_width
        else:
            right_ab = left_ab = max(self.lanes_ab, self.lanes_ba) * lane_width / 2.0
        return (left_ab, right_ab) if end == 0 else (right_ab, left_ab)


@dataclass
class _Lane:
    points: np.ndarray
    speed: float
    h_start: np.ndarray  # unit heading at the first point
    h_end: np.ndarray  # unit heading at the last point
    cls: str
    dense: np.ndarray | None = None  # finely sampled curve; None -> `points` are exact (straight)
    road: int = -1  # road of a road lane, -1 for a connector
    node: int = -1  # node of a connector, -1 for a road lane
    loop: bool = False  # a U-turn or cul-de-sac turning loop
    is_intersection: bool = False
    turn: int = TURN_NONE
    traffic_control: bool = False
    signal: int = -1
    phase: int = 0
    stop: bool = False
    give_way: bool = False
    weight: float = 1.0  # route-choice weight when this lane is a successor
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left: int = -1
    right: int = -1


@dataclass(frozen=True)
class NetworkLayout:
    """What the builder knew beyond the `RoadNetwork` (for plots and geometry checks).

    lane_class: (L,) road class of each lane ("connector" for connectors); lane_road: (L,) road index of a
    road lane (-1 for connectors); lane_node: (L,) node of a connector (-1 for road lanes); lane_loop: (L,)
    bool, a U-turn or cul-de-sac turning loop; node_xy (N, 2),
    node_kind (N,), node_radius (N,) the largest arm radius of each node (its junction area);
    road_class (R,) and road_curve (R,) of every road.
    """

    lane_class: np.ndarray
    lane_road: np.ndarray
    lane_node: np.ndarray
    lane_loop: np.ndarray
    node_xy: np.ndarray
    node_kind: np.ndarray
    node_radius: np.ndarray
    road_class: np.ndarray
    road_curve: tuple[Curve, ...]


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


def curve_speed(dense: np.ndarray, peak: bool = False) -> float:
    """Highest speed (m/s) through a sampled curve at `LATERAL_ACCEL`, from its mean curvature (total turn /
    length, as drivers smooth a junction turn) or, with `peak`, from its sharpest 5 m stretch (turning loops,
    whose curvature is far from uniform), whichever is lower."""
    steps = np.diff(dense, axis=0)
    seg = np.linalg.norm(steps, axis=1)
    heading = np.unwrap(np.arctan2(steps[:, 1], steps[:, 0]))
    arc = float(seg.sum())
    k = abs(float(heading[-1] - heading[0])) / arc if arc > 0 else 0.0
    if peak and len(seg) > 2:
        mid = np.cumsum(seg) - 0.5 * seg
        j = np.minimum(np.searchsorted(mid, mid + min(5.0, arc)), len(mid) - 1)
        k = max(k, float(np.max(np.abs(heading[j] - heading) / np.maximum(mid[j] - mid, 1e-9))))
    return float(np.sqrt(LATERAL_ACCEL / k)) if k > 1e-4 else float("inf")


class NetworkBuilder:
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


def _snap(curve: Curve, p0: np.ndarray, p1: np.ndarray) -> Curve:
    """`curve`, checked to run from p0 to p1 (ring arcs are computed from the centre, nodes from angles)."""
    if np.linalg.norm(curve.point(0.0) - p0) > 1e-6 or np.linalg.norm(curve.point(curve.length) - p1) > 1e-6:
        raise ValueError("ring arc does not join its nodes")
    return curve
