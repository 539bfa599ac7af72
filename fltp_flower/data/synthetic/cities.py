"""The two built-in synthetic cities: URBAN (dense signalised grid) and SUBURB (arterials, T-junctions, ramps).

Geometry is fixed (independent of any seed), like a real city; traffic varies with the seed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache

import numpy as np

from fltp_flower.data.synthetic.roads import NetworkBuilder, RoadNetwork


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


CITY_STYLES: dict[str, CityStyle] = {
    "URBAN": CityStyle(
        city_id=90001,
        vehicles_per_km=(8.0, 55.0),
        inflow_per_entry=(0.03, 0.25),
        speed_factor=(0.75, 1.1),
        max_accel=1.5,
        comfort_decel=2.0,
        headway=(1.0, 1.8),
        lane_change_rate=0.03,
        pedestrians_per_sidewalk=0.6,
        window_mix=(0.2, 0.2, 0.25, 0.35),
        record_per_scene_s=0.07,
    ),
    "SUBURB": CityStyle(
        city_id=90002,
        vehicles_per_km=(4.0, 30.0),
        inflow_per_entry=(0.05, 0.35),
        speed_factor=(0.85, 1.15),
        max_accel=1.8,
        comfort_decel=2.5,
        headway=(0.9, 1.6),
        lane_change_rate=0.05,
        pedestrians_per_sidewalk=0.0,
        window_mix=(0.12, 0.12, 0.2, 0.56),
        record_per_scene_s=0.12,
    ),
}
CITIES = tuple(CITY_STYLES)

BLOCK = 100.0  # URBAN block size, m
GRID = 6  # URBAN nodes per side


def _urban() -> RoadNetwork:
    timing_rng = np.random.default_rng(90001)
    b = NetworkBuilder(
        "URBAN",
        lane_id_base=90001 * 100_000,
        segment_length=18.0,
        turn_weights=(1.0, 0.5, 0.5),
        junction_margin=5.0,
    )
    grid = np.empty((GRID, GRID), dtype=np.int64)
    for i in range(GRID):
        for j in range(GRID):
            cycle = float(timing_rng.uniform(45.0, 70.0))
            grid[i, j] = b.node(
                i * BLOCK,
                j * BLOCK,
                "signal",
                timing=(cycle, float(timing_rng.uniform(0, cycle)), float(timing_rng.uniform(0.4, 0.6))),
            )
    for i in range(GRID):
        for j in range(GRID):
            if i + 1 < GRID:
                b.road(int(grid[i, j]), int(grid[i + 1, j]), (2, 2), speed=12.5)
            if j + 1 < GRID:
                b.road(int(grid[i, j]), int(grid[i, j + 1]), (2, 2), speed=12.5)
    far = (GRID - 1) * BLOCK
    for k in range(GRID):  # boundary arms, where traffic enters and leaves
        for x, y, node in (
            (k * BLOCK, -BLOCK, grid[k, 0]),
            (k * BLOCK, far + BLOCK, grid[k, -1]),
            (-BLOCK, k * BLOCK, grid[0, k]),
            (far + BLOCK, k * BLOCK, grid[-1, k]),
        ):
            b.road(b.node(x, y, "end"), int(node), (2, 2), speed=12.5)
    sidewalks = []
    for k in range(GRID):
        for off in (-9.0, 9.0):
            c = k * BLOCK + off
            sidewalks.append(((-60.0, c), (far + 60.0, c)))
            sidewalks.append(((c, -60.0), (c, far + 60.0)))
    return b.build(sidewalks)


def _suburb() -> RoadNetwork:
    b = NetworkBuilder(
        "SUBURB",
        lane_id_base=90002 * 100_000,
        segment_length=28.0,
        turn_weights=(1.0, 0.5, 0.5),
        minor_turn_factor=0.3,
    )

    def arterial(
        y: float, junctions: list[tuple[float, str, float]], merges: list[float]
    ) -> dict[float, int]:
        """Nodes along an east-west arterial; junction = (x, kind, side road end y offset)."""
        xs = sorted(
            [(0.0, "end")]
            + [(x, k) for x, k, _ in junctions]
            + [(x, "merge") for x in merges]
            + [(2000.0, "end")]
        )
        nodes = {x: b.node(x, y, kind, timing=(70.0, 13.0 * x / 250.0, 0.65)) for x, kind in xs}
        keys = sorted(nodes)
        for x0, x1 in itertools.pairwise(keys):
            b.road(nodes[x0], nodes[x1], (2, 2), speed=22.0)
        for x, _, dy in junctions:
            if dy:
                b.road(nodes[x], b.node(x, y + dy, "end"), (1, 1), speed=12.0, minor=True)
        return nodes

    a1 = arterial(
        0.0,
        [
            (250.0, "stop", -200.0),
            (500.0, "stop", 200.0),
            (750.0, "stop", -200.0),
            (1000.0, "signal", -300.0),
            (1250.0, "stop", 220.0),
            (1500.0, "stop", -200.0),
            (1750.0, "signal", 200.0),
        ],
        merges=[1400.0],
    )
    a2 = arterial(
        600.0,
        [
            (300.0, "stop", 200.0),
            (600.0, "stop", -200.0),
            (1000.0, "signal", 0.0),
            (1400.0, "stop", 200.0),
            (1700.0, "stop", -200.0),
        ],
        merges=[800.0],
    )
    b.road(a1[1000.0], a2[1000.0], (1, 1), speed=15.0)  # collector between the arterials
    b.road(b.node(1100.0, -90.0, "end"), a1[1400.0], (1, 0), speed=18.0, ramp=True)  # on-ramp (merge)
    b.road(a2[800.0], b.node(500.0, 690.0, "end"), (1, 0), speed=18.0, ramp=True)  # off-ramp (diverge)
    return b.build()


@cache
def city_network(city: str) -> RoadNetwork:
    """The (cached) road network of a built-in city."""
    if city == "URBAN":
        return _urban()
    if city == "SUBURB":
        return _suburb()
    raise ValueError(f"unknown synthetic city {city!r}; choose from {CITIES}")
