"""The vocabulary of the road-network builder: node kinds, road classes, default speeds and the geometric
constants of junctions, kerbs, crosswalks and sidewalks; the builder's records of nodes, roads and lanes; the
`NetworkLayout` it leaves for plots; and the curve helpers (resampling, Bezier connectors, curve speed)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fltp_flower.data.synthetic.geometry import Curve
from fltp_flower.data.synthetic.network import POINTS_PER_LANE, TURN_NONE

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


def _snap(curve: Curve, p0: np.ndarray, p1: np.ndarray) -> Curve:
    """`curve`, checked to run from p0 to p1 (ring arcs are computed from the centre, nodes from angles)."""
    if np.linalg.norm(curve.point(0.0) - p0) > 1e-6 or np.linalg.norm(curve.point(curve.length) - p1) > 1e-6:
        raise ValueError("ring arc does not join its nodes")
    return curve
