"""The simulation's view of a city: lanes (a `LaneMap`) plus arrays for vectorised traffic."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fltp_flower.data.scene import LaneMap

POINTS_PER_LANE = 10  # centerline points in the map (as in Argoverse)
SIM_POINTS = 33  # arc-length-uniform points the simulation follows (smooth headings in curves)
TURN_NONE, TURN_LEFT, TURN_RIGHT = 0, 1, 2


@dataclass(frozen=True)
class RoadNetwork:
    """A city's lanes with the simulation view of them. L lanes, S = most successors of a lane.

    Attributes:
        city: city name.
        lanes: the vector map (what is written to the XML file).
        points: (L, SIM_POINTS, 2) the centerline resampled at equal arc-length `spacing` (L,) m (connectors
            from their exact Bezier curve); length: (L,) m.
        speed_limit: (L,) m/s.
        successor_rows: (L, S) int64 rows of successor lanes, -1 padded; successor_cumprob: (L, S) the
            cumulative route-choice probability of each successor (1.0 on padding).
        left_row / right_row: (L,) int64 row of the same-direction neighbour, -1 when none.
        signal_node: (L,) int64 signal index controlling entry into this connector, -1 when none;
            signal_phase: (L,) int8 phase (0 or 1) that gives it green.
        stop_controlled: (L,) bool, connector entered from a stop sign.
        entry_rows: (E,) int64 lanes without predecessors (where vehicles enter the city).
        signal_cycle / signal_offset / signal_split: (J,) cycle length s, offset s, phase-0 green share.
        sidewalks: (W, 2, 2) start and end point of each straight pedestrian path (along the kerbs).
        yield_controlled: (L,) bool, connector whose entrants give way without a full stop (roundabout
            entries, slip lanes, minor merges).
        kerb_slots: (P, 3) float64 [x, y, heading] where a vehicle may park beside the kerb (outside the
            driving lanes, clear of junctions and of each other); kerb_lane: (P,) int64 the lane row the
            slot lies beside (the outer lane), kerb_s: (P,) float64 the arc length on that lane.
        crosswalks: (X, 2, 2) start and end point of each pedestrian crossing over a road arm.
    """

    city: str
    lanes: LaneMap
    points: np.ndarray
    spacing: np.ndarray
    length: np.ndarray
    speed_limit: np.ndarray
    successor_rows: np.ndarray
    successor_cumprob: np.ndarray
    left_row: np.ndarray
    right_row: np.ndarray
    signal_node: np.ndarray
    signal_phase: np.ndarray
    stop_controlled: np.ndarray
    entry_rows: np.ndarray
    signal_cycle: np.ndarray
    signal_offset: np.ndarray
    signal_split: np.ndarray
    sidewalks: np.ndarray
    yield_controlled: np.ndarray
    kerb_slots: np.ndarray
    kerb_lane: np.ndarray
    kerb_s: np.ndarray
    crosswalks: np.ndarray

    @property
    def num_lanes(self) -> int:
        return int(self.length.shape[0])
