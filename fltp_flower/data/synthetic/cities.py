"""The two built-in synthetic cities, each with easy and hard places (road classes with realistic limits).

URBAN: a signalised core grid with arterials, collectors and residential 1+1 blocks (two-way and all-way stops),
a diagonal avenue meeting the grid at 45 degrees, a curved crescent, an offset junction and a roundabout in a
corner. SUBURB: gently curved arterials with signals, stop and yield T-junctions, side roads at 60-75 degrees,
collectors, a roundabout, residential crescents and cul-de-sacs, an on-ramp and an off-ramp.

Geometry is fixed (independent of any seed), like a real city; traffic varies with the seed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache

import numpy as np

from fltp_flower.data.synthetic.geometry import Curve
from fltp_flower.data.synthetic.roads import NetworkBuilder, NetworkLayout, RoadNetwork


@dataclass(frozen=True)
class CityStyle:
    """Traffic behaviour of a city (used by the simulation and the window cutter).

    Attributes:
        city_id: number in the map file name (`pruned_argoverse_{CITY}_{ID}_vector_map.xml`).
        vehicles_per_km: initial lane density range (vehicles per lane-km), drawn per simulation chunk.
        inflow_per_entry: mean inflow range (vehicles/s per entry lane), drawn per chunk.
        speed_factor: range of a driver's desired speed / speed limit.
        max_accel / comfort_decel: IDM a and b (m/s^2); headway: IDM T range (s).
        lane_change_rate: discretionary lane-change attempts per vehicle-second.
        pedestrians_per_sidewalk: pedestrians per 100 m of sidewalk.
        window_mix: target shares of focal windows (left turn, right turn, straight through a junction, other).
        record_per_scene_s: simulated seconds recorded per scene cut (more = fewer scenes share a moment).
    """

    city_id: int
    vehicles_per_km: tuple[float, float]
    inflow_per_entry: tuple[float, float]
    speed_factor: tuple[float, float]
    max_accel: float
    comfort_decel: float
    headway: tuple[float, float]
    lane_change_rate: float
    pedestrians_per_sidewalk: float
    window_mix: tuple[float, float, float, float]
    record_per_scene_s: float
    parked_share: tuple[float, float] = (0.25, 0.55)  # share of kerb slots holding a parked car, per chunk


CITY_STYLES: dict[str, CityStyle] = {
    "URBAN": CityStyle(
        city_id=90001,
        vehicles_per_km=(3.0, 14.0),
        inflow_per_entry=(0.03, 0.2),
        speed_factor=(0.85, 1.15),
        max_accel=1.6,
        comfort_decel=2.0,
        headway=(1.0, 1.8),
        lane_change_rate=0.03,
        pedestrians_per_sidewalk=0.3,
        window_mix=(0.1, 0.08, 0.2, 0.62),
        record_per_scene_s=0.09,
        parked_share=(0.05, 0.25),
    ),
    "SUBURB": CityStyle(
        city_id=90002,
        vehicles_per_km=(6.0, 30.0),
        inflow_per_entry=(0.1, 0.4),
        speed_factor=(0.85, 1.15),
        max_accel=1.8,
        comfort_decel=2.5,
        headway=(0.9, 1.6),
        lane_change_rate=0.05,
        pedestrians_per_sidewalk=0.1,
        window_mix=(0.1, 0.08, 0.22, 0.6),
        record_per_scene_s=0.03,
        parked_share=(0.2, 0.5),
    ),
}
CITIES = tuple(CITY_STYLES)

BLOCK = 100.0  # URBAN block size, m
GRID = 6  # URBAN grid lines per direction
# URBAN grid lines: class and lanes per direction, by index (y = 100 j for rows, x = 100 i for columns)
URBAN_ROWS = (
    ("residential", 1),
    ("collector", 2),
    ("residential", 1),
    ("arterial", 2),
    ("residential", 1),
    ("collector", 1),
)
URBAN_COLS = (
    ("residential", 1),
    ("collector", 2),
    ("arterial", 2),
    ("residential", 1),
    ("collector", 2),
    ("residential", 1),
)
URBAN_SPEEDS = {"arterial": 15.0, "collector": 12.5, "residential": 8.9, "ring": 8.0}
SUBURB_SPEEDS = {"arterial": 16.7, "collector": 13.4, "residential": 9.7, "ramp": 17.5, "ring": 8.5}
_RANK = {"residential": 1, "collector": 2, "arterial": 3}


def _control(a: str, b: str, arms: int = 4) -> str:
    """Junction control where roads of classes a and b meet (URBAN rules)."""
    hi, lo = max(_RANK[a], _RANK[b]), min(_RANK[a], _RANK[b])
    if hi == 3 or lo == 2:
        return "signal"
    if hi == 2 or arms == 3:
        return "stop"
    return "allstop"


def _urban() -> tuple[RoadNetwork, NetworkLayout]:
    timing_rng = np.random.default_rng(90001)
    b = NetworkBuilder(
        "URBAN",
        lane_id_base=90001 * 100_000,
        segment_length=18.0,
        turn_weights=(1.0, 0.5, 0.5),
        junction_margin=5.0,
        class_speeds=URBAN_SPEEDS,
        parking_classes=("residential", "collector"),
        sidewalk_classes=("arterial", "collector", "residential"),
        crosswalk_kinds=("signal", "stop", "allstop"),
    )

    def timing() -> tuple[float, float, float]:
        cycle = float(timing_rng.uniform(45.0, 70.0))
        return cycle, float(timing_rng.uniform(0, cycle)), float(timing_rng.uniform(0.4, 0.6))

    def junction(x: float, y: float, kind: str, **kw) -> int:
        return b.node(x, y, kind, timing=timing() if kind == "signal" else (60.0, 0.0, 0.5), **kw)

    far = (GRID - 1) * BLOCK
    u_turns = {(2, 1), (2, 3), (4, 3)}
    # lines: nodes along each grid row / column as {coordinate along the line: node}
    rows: list[dict[float, int]] = [{} for _ in range(GRID)]
    cols: list[dict[float, int]] = [{} for _ in range(GRID)]
    for i in range(GRID):
        for j in range(GRID):
            if (i, j) == (GRID - 1, 0):
                continue  # the roundabout's corner
            kind = _control(URBAN_COLS[i][0], URBAN_ROWS[j][0])
            n = junction(i * BLOCK, j * BLOCK, kind, u_turn=(i, j) in u_turns)
            rows[j][i * BLOCK] = n
            cols[i][j * BLOCK] = n
    # the diagonal avenue y = x + 50 (a 2+2 collector) crosses the grid lines mid-block at 45 degrees
    avenue = "collector"
    diagonal = {-100.0: b.node(-100.0, -50.0, "end"), 550.0: b.node(550.0, 600.0, "end")}
    for k in range(GRID - 1):
        col_kind = _control(URBAN_COLS[k][0], avenue)
        n = junction(k * BLOCK, k * BLOCK + 50.0, col_kind)
        cols[k][k * BLOCK + 50.0], diagonal[k * BLOCK] = n, n
        row_kind = _control(URBAN_ROWS[k + 1][0], avenue)
        n = junction((k + 1) * BLOCK - 50.0, (k + 1) * BLOCK, row_kind)
        rows[k + 1][(k + 1) * BLOCK - 50.0], diagonal[(k + 1) * BLOCK - 50.0] = n, n
    # an offset junction on the arterial row y = 300 (streets from the south at x = 30, from the north at 65),
    # and a curved crescent from (30, 400) to the collector x = 100 at y = 460
    t_nodes = {
        "s_lo": (30.0, 200.0, 2),
        "s_hi": (30.0, 300.0, 3),
        "n_lo": (65.0, 300.0, 3),
        "n_hi": (65.0, 400.0, 4),
        "cres": (30.0, 400.0, 4),
    }
    t = {}
    for name, (x, y, j) in t_nodes.items():
        t[name] = junction(x, y, _control(URBAN_ROWS[j][0], "residential", arms=3))
        rows[j][x] = t[name]
    crescent_end = junction(100.0, 460.0, _control(URBAN_COLS[1][0], "residential", arms=3))
    cols[1][460.0] = crescent_end
    b.road(t["s_lo"], t["s_hi"], (1, 1), cls="residential")
    b.road(t["n_lo"], t["n_hi"], (1, 1), cls="residential")
    b.road(t["cres"], crescent_end, (1, 1), cls="residential", via=[(30.0, 460.0)], radius=45.0)
    # the roundabout in the south-east corner, radius 18 m
    ring = b.roundabout(far, 0.0, 18.0, [0.0, 90.0, 180.0, 270.0])
    ring_e, ring_n, ring_w, ring_s = ring
    rows[0][far - 18.0] = ring_w
    cols[GRID - 1][18.0] = ring_n
    b.road(ring_e, b.node(far + BLOCK, 0.0, "end"), (1, 1), cls="residential")
    b.road(b.node(far, -BLOCK, "end"), ring_s, (1, 1), cls="residential")
    # boundary arms where traffic enters and leaves (not where the avenue leaves the grid)
    for k in range(GRID):
        if k != 0:
            rows[k][-BLOCK] = b.node(-BLOCK, k * BLOCK, "end")
        if k != GRID - 1:
            cols[k][far + BLOCK] = b.node(k * BLOCK, far + BLOCK, "end")
        if k != GRID - 1:
            cols[k][-BLOCK] = b.node(k * BLOCK, -BLOCK, "end")
        if k != 0:
            rows[k][far + BLOCK] = b.node(far + BLOCK, k * BLOCK, "end")
    for line, spec in itertools.chain(zip(rows, URBAN_ROWS), zip(cols, URBAN_COLS)):
        cls, n_lanes = spec
        for x0, x1 in itertools.pairwise(sorted(line)):
            b.road(line[x0], line[x1], (n_lanes, n_lanes), cls=cls)
    for x0, x1 in itertools.pairwise(sorted(diagonal)):
        b.road(diagonal[x0], diagonal[x1], (2, 2), cls=avenue, speed=13.4)
    net = b.build()
    return net, b.layout


def _rotate(v: np.ndarray, degrees: float) -> np.ndarray:
    a = np.deg2rad(degrees)
    return np.array([np.cos(a) * v[0] - np.sin(a) * v[1], np.sin(a) * v[0] + np.cos(a) * v[1]])


class _Corridor:
    """A road along one smooth master curve through `points`, cut into roads at its nodes."""

    def __init__(self, b: NetworkBuilder, points: list[tuple[float, float]], radius: float) -> None:
        self.b, self.curve = b, Curve.through(points, radius)
        self._s = np.linspace(0.0, self.curve.length, 2001)
        self._xy = self.curve.at(self._s)[0]
        self.nodes: dict[float, int] = {}

    def station(self, value: float, axis: int = 0) -> float:
        """Arc length where the curve's x (axis 0) or y (axis 1) first reaches `value` (monotone curves)."""
        coord = self._xy[:, axis]
        if coord[-1] < coord[0]:
            return float(np.interp(-value, -coord, self._s))
        return float(np.interp(value, coord, self._s))

    def add(self, s: float, kind: str, **kw) -> int:
        p = self.curve.point(s)
        self.nodes[s] = self.b.node(float(p[0]), float(p[1]), kind, **kw)
        return self.nodes[s]

    def at(self, value: float, kind: str, axis: int = 0, **kw) -> tuple[int, np.ndarray]:
        """A node where the curve reaches `value`; returns it and the curve's unit tangent there."""
        s = self.station(value, axis)
        return self.add(s, kind, **kw), self.curve.tangent(s)

    def close(
        self, lanes: tuple[int, int], cls: str, speed: float | None = None, start=None, end=None
    ) -> None:
        """Add the end nodes (unless given) and the roads between consecutive nodes."""
        if 0.0 not in self.nodes:
            self.nodes[0.0] = start if start is not None else self.add(0.0, "end")
        if self.curve.length not in self.nodes:
            self.nodes[self.curve.length] = end if end is not None else self.add(self.curve.length, "end")
        keys = sorted(self.nodes)
        for s0, s1 in itertools.pairwise(keys):
            self.b.road(
                self.nodes[s0], self.nodes[s1], lanes, cls=cls, speed=speed, curve=self.curve.sub(s0, s1)
            )


def _spur(
    b: NetworkBuilder,
    node: int,
    heading: np.ndarray,
    length: float,
    kind: str = "end",
    cls: str = "residential",
    lanes: tuple[int, int] = (1, 1),
    bend: float = 0.0,
    **kw,
) -> int:
    """A road leaving `node` with unit `heading`, `length` m long (chord), bending by `bend` degrees; returns
    its far node."""
    chord = _rotate(heading, bend / 2.0)
    p = b.xy(node) + length * chord
    far = b.node(float(p[0]), float(p[1]), kind, **kw)
    b.road(node, far, lanes, cls=cls, bend=np.deg2rad(bend))
    return far


def _suburb() -> tuple[RoadNetwork, NetworkLayout]:
    b = NetworkBuilder(
        "SUBURB",
        lane_id_base=90002 * 100_000,
        segment_length=28.0,
        turn_weights=(1.0, 0.5, 0.5),
        minor_turn_factor=0.3,
        class_speeds=SUBURB_SPEEDS,
        parking_classes=("residential",),
        sidewalk_classes=("arterial", "collector", "residential"),
        crosswalk_kinds=("signal",),
    )

    def signal(offset: float) -> dict:
        return {"timing": (70.0, offset, 0.65)}

    # two gently curved east-west arterials
    a1 = _Corridor(b, [(0.0, 0.0), (450.0, 35.0), (1000.0, -15.0), (1550.0, 45.0), (2000.0, 0.0)], 700.0)
    a2 = _Corridor(b, [(0.0, 650.0), (600.0, 700.0), (1300.0, 630.0), (2000.0, 600.0)], 700.0)

    def south(t: np.ndarray, deg: float) -> np.ndarray:  # a side road leaving to the right of eastbound
        return _rotate(t, -deg)

    def north(t: np.ndarray, deg: float) -> np.ndarray:
        return _rotate(t, deg)

    n, t = a1.at(250.0, "stop")
    _spur(b, n, south(t, 65.0), 230.0, bend=-12.0)  # to the city edge
    c2_south, t_c2 = a1.at(420.0, "stop")
    n, t = a1.at(700.0, "yield")
    _spur(b, n, south(t, 120.0), 170.0, kind="culdesac", bend=20.0)
    c1_south, t_c1 = a1.at(1000.0, "signal", u_turn=True, **signal(0.0))
    _spur(b, c1_south, south(t_c1, 88.0), 260.0, cls="collector", bend=10.0)
    m_south, _ = a1.at(1250.0, "stop")
    n, t_merge = a1.at(1400.0, "merge")
    ramp_out = _rotate(-t_merge, 12.0)
    p1 = b.xy(n) + 90.0 * ramp_out
    p0 = p1 + 160.0 * _rotate(ramp_out, 20.0)
    b.road(b.node(*p0, "end"), n, (1, 0), cls="ramp", via=[tuple(p1)], radius=150.0)
    n, t = a1.at(1600.0, "stop")
    _spur(b, n, south(t, 70.0), 220.0, bend=15.0)
    c3_south, t_c3 = a1.at(1800.0, "signal", **signal(35.0))
    _spur(b, c3_south, south(t_c3, 105.0), 150.0, kind="culdesac", bend=-25.0)
    a1.close((2, 2), "arterial")

    n, t = a2.at(550.0, "yield")
    _spur(b, n, north(t, 72.0), 200.0, bend=10.0)
    n, t_merge = a2.at(800.0, "merge")
    ramp_out = _rotate(-t_merge, -12.0)
    p1 = b.xy(n) + 90.0 * ramp_out
    p2 = p1 + 150.0 * _rotate(ramp_out, -22.0)
    b.road(n, b.node(*p2, "end"), (1, 0), cls="ramp", via=[tuple(p1)], radius=150.0)
    c1_north, t = a2.at(1000.0, "signal", u_turn=True, **signal(20.0))
    _spur(b, c1_north, north(t, 95.0), 200.0, cls="collector", bend=-8.0)
    c2_north, _ = a2.at(330.0, "stop")
    k_north, _ = a2.at(1400.0, "stop")
    c3_north, _ = a2.at(1750.0, "signal", **signal(55.0))
    a2.close((2, 2), "arterial")

    # the roundabout on collector C1 between the arterials, and its neighbourhoods
    ring_e, ring_n, ring_w, ring_s = b.roundabout(1020.0, 330.0, 17.0, [0.0, 90.0, 180.0, 270.0])
    b.road(c1_south, ring_s, (1, 1), cls="collector", via=[(1000.0, 150.0), (1020.0, 250.0)], radius=200.0)
    b.road(ring_n, c1_north, (1, 1), cls="collector", via=[(1020.0, 420.0), (1000.0, 560.0)], radius=200.0)
    # collector C2 (west), curved, with a T for the street from the roundabout
    a1_xy, a2_xy = b.xy(c2_south), b.xy(c2_north)
    c2 = _Corridor(
        b,
        [
            tuple(a1_xy),
            tuple(a1_xy + 70.0 * north(t_c2, 110.0)),
            (360.0, 330.0),
            tuple(a2_xy - 60.0 * np.array([0.0, 1.0])),
            tuple(a2_xy),
        ],
        250.0,
    )
    q = c2.add(c2.station(330.0, axis=1), "stop")
    c2.close((1, 1), "collector", start=c2_south, end=c2_north)
    p = b.node(700.0, 330.0, "allstop", crosswalks=True)
    b.road(p, ring_w, (1, 1), cls="residential", bend=np.deg2rad(6.0))
    b.road(q, p, (1, 1), cls="residential", via=[(540.0, 300.0)], radius=200.0)
    _spur(b, p, np.array([0.0, 1.0]), 140.0, kind="culdesac", bend=30.0)
    _spur(b, p, np.array([0.0, -1.0]), 130.0, kind="culdesac", bend=-20.0)
    # east: a street to M (a free T, with the side road from A1), a crescent loop M -> K, K (yield)
    m = b.node(1250.0, 330.0, "free")
    b.road(ring_e, m, (1, 1), cls="residential")
    b.road(m_south, m, (1, 1), cls="residential", via=[(1240.0, 150.0)], radius=150.0)
    k = b.node(1540.0, 330.0, "yield")
    b.road(m, k, (1, 1), cls="residential", bend=np.deg2rad(-8.0))
    crescent = _Corridor(b, [(1250.0, 330.0), (1320.0, 440.0), (1470.0, 440.0), (1540.0, 330.0)], 60.0)
    top = crescent.at(1400.0, "free")[0]
    crescent.close((1, 1), "residential", start=m, end=k)
    b.road(top, k_north, (1, 1), cls="residential", bend=np.deg2rad(-10.0))
    _spur(b, k, np.array([1.0, 0.0]), 150.0, kind="culdesac", bend=15.0)
    # collector C3 (east) between the arterials
    b.road(
        c3_south,
        c3_north,
        (1, 1),
        cls="collector",
        via=[(1830.0, 200.0), (1760.0, 450.0)],
        radius=200.0,
        parking=True,
    )
    net = b.build()
    return net, b.layout


@cache
def _city(city: str) -> tuple[RoadNetwork, NetworkLayout]:
    if city == "URBAN":
        return _urban()
    if city == "SUBURB":
        return _suburb()
    raise ValueError(f"unknown synthetic city {city!r}; choose from {CITIES}")


def city_network(city: str) -> RoadNetwork:
    """The (cached) road network of a built-in city."""
    return _city(city)[0]


def city_layout(city: str) -> NetworkLayout:
    """What the builder knew beyond the network (road classes, junction of each connector, node areas)."""
    return _city(city)[1]
