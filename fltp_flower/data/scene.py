"""The one in-memory scene type used by every reader, the complexity scorer and the feature builders.

Shapes: N agents (every track that appears in the 5 s window), T = 50 timestamps (20 observed + 30 future
at 10 Hz), L lane segments near the scene, P_l centerline points of lane l. Coordinates are city-frame
metres (float64), as in the source files.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

HISTORICAL_STEPS = 20
FUTURE_STEPS = 30
NUM_STEPS = HISTORICAL_STEPS + FUTURE_STEPS

TURN_DIRECTIONS = ("NONE", "LEFT", "RIGHT")  # index = code used in `LaneMap.turn_direction`
NO_LANE = -1  # `LaneMap.left_neighbor` / `right_neighbor` when the lane has no neighbour


@dataclass(frozen=True)
class LaneMap:
    """Lane segments of a vector map (a whole city, or the lanes near one scene).

    Attributes:
        lane_ids: (L,) int64 lane ids.
        centerlines: L arrays of shape (P_l, 2) float64, ordered centerline points (city frame).
        is_intersection: (L,) bool.
        turn_direction: (L,) int8, 0 NONE / 1 LEFT / 2 RIGHT (`TURN_DIRECTIONS`).
        has_traffic_control: (L,) bool.
        left_neighbor: (L,) int64 lane id of the left neighbour, `NO_LANE` when there is none.
        right_neighbor: (L,) int64 lane id of the right neighbour, `NO_LANE` when there is none.
        predecessors: L tuples of predecessor lane ids (possibly outside this map).
        successors: L tuples of successor lane ids (possibly outside this map).
    """

    lane_ids: np.ndarray
    centerlines: tuple[np.ndarray, ...]
    is_intersection: np.ndarray
    turn_direction: np.ndarray
    has_traffic_control: np.ndarray
    left_neighbor: np.ndarray
    right_neighbor: np.ndarray
    predecessors: tuple[tuple[int, ...], ...]
    successors: tuple[tuple[int, ...], ...]

    def __len__(self) -> int:
        return int(self.lane_ids.shape[0])

    @staticmethod
    def empty() -> LaneMap:
        """A map with no lanes (scenes read without a map)."""
        return LaneMap(
            lane_ids=np.zeros(0, np.int64),
            centerlines=(),
            is_intersection=np.zeros(0, bool),
            turn_direction=np.zeros(0, np.int8),
            has_traffic_control=np.zeros(0, bool),
            left_neighbor=np.zeros(0, np.int64),
            right_neighbor=np.zeros(0, np.int64),
            predecessors=(),
            successors=(),
        )

    def subset(self, rows: np.ndarray) -> LaneMap:
        """The lanes at positions `rows` ((L',) int) of this map, in that order."""
        rows = np.asarray(rows, dtype=np.int64)
        return LaneMap(
            lane_ids=self.lane_ids[rows],
            centerlines=tuple(self.centerlines[i] for i in rows),
            is_intersection=self.is_intersection[rows],
            turn_direction=self.turn_direction[rows],
            has_traffic_control=self.has_traffic_control[rows],
            left_neighbor=self.left_neighbor[rows],
            right_neighbor=self.right_neighbor[rows],
            predecessors=tuple(self.predecessors[i] for i in rows),
            successors=tuple(self.successors[i] for i in rows),
        )


@dataclass(frozen=True)
class Scene:
    """One forecasting sequence: every track over the 50 timestamps plus the lanes around it.

    Attributes:
        seq_id: sequence id (the CSV stem, or the AV2 scenario id).
        city: city name (e.g. "PIT", "MIA", a synthetic city's name).
        timestamps: (T,) float64 seconds, ascending.
        track_ids: (N,) str track ids, in order of first appearance.
        object_types: (N,) str, "AGENT" (the focal agent), "AV" or "OTHERS".
        positions: (N, T, 2) float64 city-frame xy; 0 where `valid` is False.
        valid: (N, T) bool, True where the track has a position at that timestamp.
        agent_index: row of the focal ("AGENT") track.
        av_index: row of the "AV" track.
        lanes: lanes near the scene (empty when read without a map).
        source: where the scene was read from (a file path), for error messages and provenance.
    """

    seq_id: str
    city: str
    timestamps: np.ndarray
    track_ids: np.ndarray
    object_types: np.ndarray
    positions: np.ndarray
    valid: np.ndarray
    agent_index: int
    av_index: int
    lanes: LaneMap = field(default_factory=LaneMap.empty)
    source: str = ""

    @property
    def num_agents(self) -> int:
        return int(self.positions.shape[0])

    @property
    def focal_track(self) -> np.ndarray:
        """(T, 2) xy of the focal agent (always fully valid in Argoverse v1)."""
        return self.positions[self.agent_index]
