"""Conflict zones of a road network: where two lanes' swept areas meet, and who gives way there.

A conflict is a pair of lanes (i, j) whose centerlines come closer than `CONFLICT_DISTANCE` somewhere
(crossing, merging or diverging inside a junction), that are not one after the other on a route and not
side-by-side neighbours. Each conflict is stored twice (i, j) and (j, i) as a directed row with the arc-length
interval [enter, leave] of the zone on lane i. Priority (who yields): a lane entered from a stop sign or a
give-way line yields to every lane that has none; a left turn yields to straight and right movements; equal ranks are
first come, first served (by time to arrival; on an exact tie both may go, and zone occupancy and
the overlap guarantee of `traffic.py` settle it).

Crosswalks are zones too: for each crosswalk, the lanes that cross it and the interval on each.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from fltp_flower.data.synthetic.network import TURN_LEFT, RoadNetwork

CONFLICT_DISTANCE = 2.6  # m between centerlines: two 1.9 m wide vehicles plus a margin
CROSSWALK_HALF_WIDTH = 2.0  # m either side of a crosswalk's line that a vehicle must keep clear
RANK_YIELD, RANK_LEFT, RANK_MAJOR = 0, 1, 2
_WALK_REACH = 3.0  # m, bounding-box margin of the crosswalk prefilter (> hypot(2.0, 0.5))


@dataclass(frozen=True)
class ConflictTable:
    """R directed conflict rows and per-lane row lists; X crosswalk rows.

    Attributes:
        lane / other: (R,) int64 lane rows i and j; enter / leave: (R,) float64 zone interval on lane i (m);
            other_enter / other_leave: (R,) the zone interval on lane j.
        yields: (R,) bool, lane i gives way to lane j; first_come: (R,) bool, equal ranks.
        rows_of_lane: (L, C) int64 conflict rows of each lane (-1 padded).
        walk_lane / walk_crossing / walk_enter / walk_leave: (X,) lane row, crosswalk index, interval on the
            lane covered by that crosswalk; walk_rows_of_lane: (L, D) int64 (-1 padded).
    """

    lane: np.ndarray
    other: np.ndarray
    enter: np.ndarray
    leave: np.ndarray
    other_enter: np.ndarray
    other_leave: np.ndarray
    yields: np.ndarray
    first_come: np.ndarray
    rows_of_lane: np.ndarray
    walk_lane: np.ndarray
    walk_crossing: np.ndarray
    walk_enter: np.ndarray
    walk_leave: np.ndarray
    walk_rows_of_lane: np.ndarray


def lane_rank(net: RoadNetwork) -> np.ndarray:
    """(L,) int rank: stop/give-way entries lowest, left turns next, the rest highest."""
    rank = np.full(net.num_lanes, RANK_MAJOR, np.int64)
    rank[net.lanes.turn_direction == TURN_LEFT] = RANK_LEFT
    rank[net.stop_controlled | net.yield_controlled] = RANK_YIELD
    return rank


def _related(net: RoadNetwork) -> set[tuple[int, int]]:
    """Lane pairs that never conflict: one after the other (up to two steps) or side-by-side neighbours."""
    succ = [[int(s) for s in row if s >= 0] for row in net.successor_rows]
    pairs: set[tuple[int, int]] = set()
    for a in range(net.num_lanes):
        for b in succ[a]:
            pairs.add((a, b))
            for c in succ[b]:
                pairs.add((a, c))
        for n in (int(net.left_row[a]), int(net.right_row[a])):
            if n >= 0:
                pairs.add((a, n))
    return pairs | {(b, a) for a, b in pairs}


def _intervals(points: np.ndarray, spacing: np.ndarray, a: np.ndarray, b: np.ndarray, dist: float,
               batch: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Arc-length intervals where lane a's centerline is within `dist` of lane b's, for P lane pairs.

    Args:
        points: (L, N, 2) centerline points; spacing: (L,) m between them; a, b: (P,) lane rows.

    Returns:
        (enter_a, leave_a, enter_b, leave_b), each (P,) float64: the interval on lane a (first close point - 1,
        last + 1, times the spacing) and the one on lane b. Each pair must come closer than `dist`.
    """
    out = np.zeros((4, a.shape[0]))
    for lo in range(0, a.shape[0], batch):
        pa, pb = points[a[lo : lo + batch]], points[b[lo : lo + batch]]
        diff = pa[:, :, None, :] - pb[:, None, :, :]  # (B, N, N, 2)
        d = np.sqrt(np.add.reduce(diff * diff, axis=3))  # as np.linalg.norm(..., axis=-1)
        for k, close in enumerate((d.min(axis=2) < dist, d.min(axis=1) < dist)):  # lane a, lane b
            if not close.any(axis=1).all():
                raise ValueError("a conflict pair whose centerlines are never closer than `dist`")
            first = np.argmax(close, axis=1)
            last = close.shape[1] - 1 - np.argmax(close[:, ::-1], axis=1)
            lane_spacing = spacing[(a if k == 0 else b)[lo : lo + batch]]
            out[2 * k, lo : lo + batch] = (first - 1).astype(np.float64) * lane_spacing
            out[2 * k + 1, lo : lo + batch] = (last + 1).astype(np.float64) * lane_spacing
    return out[0], out[1], out[2], out[3]


_TABLES: dict[int, tuple[RoadNetwork, ConflictTable]] = {}


def conflicts_of(net: RoadNetwork) -> ConflictTable:
    """The conflict table of `net`, built once per network object (the cities' networks are cached)."""
    hit = _TABLES.get(id(net))
    if hit is None or hit[0] is not net:
        hit = _TABLES[id(net)] = (net, build_conflicts(net))
    return hit[1]


def build_conflicts(net: RoadNetwork) -> ConflictTable:
    points, spacing, n_l = net.points, net.spacing, net.num_lanes
    flat = points.reshape(-1, 2)
    owner = np.repeat(np.arange(n_l), points.shape[1])
    near = cKDTree(flat).query_pairs(CONFLICT_DISTANCE, output_type="ndarray")
    first, second = owner[near[:, 0]], owner[near[:, 1]]
    apart = first != second
    code = np.unique(np.minimum(first, second)[apart] * n_l + np.maximum(first, second)[apart])
    lane_pairs = np.stack([code // n_l, code % n_l], axis=1)  # sorted unique (a, b), a < b
    related = _related(net)
    keep = np.array([(int(a), int(b)) not in related for a, b in lane_pairs], bool).reshape(-1)
    a, b = lane_pairs[keep, 0], lane_pairs[keep, 1]
    ea, la, eb, lb = _intervals(points, spacing, a, b, CONFLICT_DISTANCE)
    rank = lane_rank(net)
    # each conflict twice, (a, b) then (b, a)
    arr = np.stack(
        [np.stack(cols, axis=1) for cols in ((a, b, ea, la, eb, lb), (b, a, eb, lb, ea, la))], axis=1
    ).reshape(-1, 6).astype(np.float64)
    yields = np.stack([rank[a] < rank[b], rank[b] < rank[a]], axis=1).reshape(-1)
    equal = np.repeat(rank[a] == rank[b], 2)
    lane = arr[:, 0].astype(np.int64)
    table_rows = _rows_of(lane, n_l)
    w_lane, w_cross, w_enter, w_leave = _crosswalk_rows(net)
    return ConflictTable(
        lane=lane,
        other=arr[:, 1].astype(np.int64),
        enter=np.maximum(arr[:, 2], 0.0),
        leave=arr[:, 3],
        other_enter=np.maximum(arr[:, 4], 0.0),
        other_leave=arr[:, 5],
        yields=yields.astype(bool),
        first_come=equal.astype(bool),
        rows_of_lane=table_rows,
        walk_lane=w_lane,
        walk_crossing=w_cross,
        walk_enter=w_enter,
        walk_leave=w_leave,
        walk_rows_of_lane=_rows_of(w_lane, n_l),
    )


def _rows_of(lane: np.ndarray, n_l: int) -> np.ndarray:
    """(L, C) rows grouped by lane, -1 padded (C >= 1)."""
    counts = np.bincount(lane, minlength=n_l) if lane.size else np.zeros(n_l, np.int64)
    out = np.full((n_l, max(1, int(counts.max(initial=0)))), -1, np.int64)
    order = np.argsort(lane, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    for l in np.flatnonzero(counts):
        out[l, : counts[l]] = order[starts[l] : starts[l] + counts[l]]
    return out


def _crosswalk_rows(net: RoadNetwork) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lanes crossing each crosswalk and the interval on the lane within CROSSWALK_HALF_WIDTH of its line.

    Only lanes whose bounding box comes within `_WALK_REACH` of the crosswalk's are tested (a point inside
    lies within hypot(CROSSWALK_HALF_WIDTH, 0.5) of the line, so no other lane has one)."""
    lanes, crossings, enters, leaves = [], [], [], []
    box_lo, box_hi = net.points.min(axis=1), net.points.max(axis=1)  # (L, 2) per-lane bounding boxes
    for x, (p, q) in enumerate(net.crosswalks):
        d = q - p
        length = float(np.linalg.norm(d))
        if length < 1e-6:
            continue
        u = d / length
        normal = np.array([-u[1], u[0]])
        near = np.flatnonzero(
            (box_lo <= np.maximum(p, q) + _WALK_REACH).all(1) & (box_hi >= np.minimum(p, q) - _WALK_REACH).all(1)
        )
        rel = net.points[near] - p  # (L', P, 2)
        along = rel @ u
        across = rel @ normal
        inside = (np.abs(across) < CROSSWALK_HALF_WIDTH) & (along > -0.5) & (along < length + 0.5)
        for k in np.flatnonzero(inside.any(axis=1)):
            idx = np.flatnonzero(inside[k])
            lane = near[k]
            lanes.append(int(lane))
            crossings.append(x)
            enters.append(max(0.0, float(idx.min() - 1) * net.spacing[lane]))
            leaves.append(float(idx.max() + 1) * net.spacing[lane])
    return (
        np.array(lanes, np.int64),
        np.array(crossings, np.int64),
        np.array(enters, np.float64),
        np.array(leaves, np.float64),
    )
