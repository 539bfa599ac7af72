"""Bodies of road users and when two of them overlap: vehicles are oriented boxes, pedestrians discs.

`overlapping_pairs` finds candidate pairs with a cheap prefilter (centre distance below the largest possible
contact distance, the box diagonal, by a sort-and-sweep over all steps at once) and then tests only those:
the separating axis theorem for two boxes (the four edge normals), the closest point of the box for a box and
a disc, the centre distance for two discs. Touching bodies count as overlapping. The simulation checks every
step with `overlapping` (pedestrians may walk past each other), the scene cutter every scene's ground truth.
"""

from __future__ import annotations

import numpy as np

VEHICLE_LENGTH = 4.5  # m; bumper-to-bumper gap = centre distance - this
VEHICLE_WIDTH = 1.9  # m
PEDESTRIAN_RADIUS = 0.3  # m

_EPS = 1e-9  # m, slack so that exactly touching bodies count as overlapping despite rounding


def _close_pairs(xy: np.ndarray, steps: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (a, b), a != b, of points xy (P, 2) at the same step less than `reach` apart.

    Sort-and-sweep in bands: points sorted by (step, y band of width `reach`, x); each is paired with the
    following points of its band whose x is within `reach`, and with the points of the next band (same
    step) within `reach` in x; then pairs at different steps or further apart than `reach` are dropped."""
    x = xy[:, 0] - xy[:, 0].min()
    band = np.floor((xy[:, 1] - xy[:, 1].min()) / reach).astype(np.int64)
    span = float(x.max()) + 2.0 * reach + 1.0  # bands are this far apart along the sweep axis
    key = (steps.astype(np.int64) * (int(band.max()) + 2) + band) * span + x
    order = np.argsort(key, kind="stable")
    key = key[order]
    index = np.arange(key.shape[0])
    same_end = np.searchsorted(key, key + reach, side="right")
    next_lo = np.searchsorted(key, key + span - reach, side="left")
    next_hi = np.searchsorted(key, key + span + reach, side="right")
    first = np.concatenate([index + 1, next_lo])
    count = np.concatenate([same_end - index - 1, next_hi - next_lo])
    total = int(count.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    a = np.repeat(np.concatenate([order, order]), count)
    b = order[np.repeat(first, count) + (np.arange(total) - np.repeat(np.cumsum(count) - count, count))]
    dx, dy = xy[b, 0] - xy[a, 0], xy[b, 1] - xy[a, 1]
    keep = (dx * dx + dy * dy < reach**2) & (steps[a] == steps[b])
    return a[keep], b[keep]


def _boxes_overlap(
    dx: np.ndarray, dy: np.ndarray, h1: np.ndarray, h2: np.ndarray, half_l: float, half_w: float
) -> np.ndarray:
    """(M,) bool: do two equal boxes (half extents half_l x half_w, headings h1, h2 (M,)) with centre offset
    (dx, dy) (M,) overlap? The separating axis test on the four edge normals, all at once."""
    c1, s1, c2, s2 = np.cos(h1), np.sin(h1), np.cos(h2), np.sin(h2)
    ax = np.stack([c1, -s1, c2, -s2])  # (4, M) axes u1, v1, u2, v2 (u = (c, s), v = (-s, c))
    ay = np.stack([s1, c1, s2, c2])
    r1 = half_l * np.abs(c1 * ax + s1 * ay) + half_w * np.abs(-s1 * ax + c1 * ay)
    r2 = half_l * np.abs(c2 * ax + s2 * ay) + half_w * np.abs(-s2 * ax + c2 * ay)
    return (np.abs(dx * ax + dy * ay) <= r1 + r2 + _EPS).all(axis=0)


def _box_disc_overlap(
    dx: np.ndarray, dy: np.ndarray, heading: np.ndarray, half_l: float, half_w: float, radius: float
) -> np.ndarray:
    """(M,) bool: does a disc of `radius` at offset (dx, dy) (M,) from a box's centre touch the box?"""
    c, s = np.cos(heading), np.sin(heading)
    along, across = dx * c + dy * s, -s * dx + c * dy
    out_l = np.maximum(np.abs(along) - half_l, 0.0)
    out_w = np.maximum(np.abs(across) - half_w, 0.0)
    return out_l**2 + out_w**2 <= (radius + _EPS) ** 2


def _pair_hits(
    xy: np.ndarray, a: np.ndarray, b: np.ndarray, h_a: np.ndarray, h_b: np.ndarray, veh_a: np.ndarray,
    veh_b: np.ndarray, half_l: float, half_w: float, radius: float,
) -> np.ndarray:
    """(M,) bool: do bodies a and b (M,) (rows of xy (P, 2); headings h_a, h_b, is-vehicle veh_a, veh_b (M,))
    overlap? Box-box, box-disc or disc-disc test, whichever the pair is."""
    dx, dy = xy[b, 0] - xy[a, 0], xy[b, 1] - xy[a, 1]
    hit = np.zeros(a.shape[0], bool)
    both = np.flatnonzero(veh_a & veh_b)
    if both.shape[0]:
        hit[both] = _boxes_overlap(dx[both], dy[both], h_a[both], h_b[both], half_l, half_w)
    mixed = np.flatnonzero(veh_a != veh_b)  # the offset of the disc from the box: d (box a) or -d (box b)
    if mixed.shape[0]:
        box_a = veh_a[mixed]
        hit[mixed] = _box_disc_overlap(
            np.where(box_a, dx[mixed], -dx[mixed]), np.where(box_a, dy[mixed], -dy[mixed]),
            np.where(box_a, h_a[mixed], h_b[mixed]), half_l, half_w, radius,
        )
    discs = ~veh_a & ~veh_b
    if discs.any():
        hit[discs] = dx[discs] ** 2 + dy[discs] ** 2 <= (2 * radius + _EPS) ** 2
    return hit


def overlapping_pairs(
    positions: np.ndarray,
    heading: np.ndarray,
    is_vehicle: np.ndarray,
    valid: np.ndarray,
    margin: float = 0.0,
) -> np.ndarray:
    """Pairs of bodies that overlap at the same step.

    Args:
        positions: (T, N, 2) centre xy (m).
        heading: (T, N) heading (rad) of each vehicle's length axis (ignored for pedestrians).
        is_vehicle: (N,) bool, True for a VEHICLE_LENGTH x VEHICLE_WIDTH box, False for a pedestrian disc
            of radius PEDESTRIAN_RADIUS.
        valid: (T, N) bool, where a body is present.
        margin: every body is grown by margin / 2 (boxes' half extents, discs' radius), so pairs closer
            than about `margin` count too.

    Returns:
        (P, 3) int64 rows [step, i, j] with i < j, sorted; touching bodies count as overlapping.
    """
    positions = np.asarray(positions, np.float64)
    heading = np.asarray(heading, np.float64)
    is_vehicle = np.asarray(is_vehicle, bool)
    valid = np.asarray(valid, bool)
    steps, cols = np.nonzero(valid)
    if steps.shape[0] < 2:
        return np.zeros((0, 3), np.int64)
    grow = 0.5 * float(margin)
    half_l, half_w = 0.5 * VEHICLE_LENGTH + grow, 0.5 * VEHICLE_WIDTH + grow
    radius = PEDESTRIAN_RADIUS + grow
    reach = 2.0 * float(np.hypot(half_l, half_w)) + _EPS  # the largest centre distance of two touching bodies
    xy = positions[steps, cols]
    a, b = _close_pairs(xy, steps, reach)
    if a.shape[0] == 0:
        return np.zeros((0, 3), np.int64)
    t, i, j = steps[a], cols[a], cols[b]
    hit = _pair_hits(xy, a, b, heading[t, i], heading[t, j], is_vehicle[i], is_vehicle[j], half_l, half_w, radius)
    t, i, j = t[hit], i[hit], j[hit]
    out = np.column_stack([t, np.minimum(i, j), np.maximum(i, j)]).astype(np.int64)
    return out[np.lexsort((out[:, 2], out[:, 1], out[:, 0]))]


def overlapping(xy: np.ndarray, heading: np.ndarray, is_vehicle: np.ndarray) -> np.ndarray:
    """(P, 2) index pairs i < j of bodies at one moment (centres (N, 2), headings (N,), is_vehicle (N,)) that
    overlap: vehicle-vehicle and vehicle-pedestrian (pedestrians walk past each other). Sorted; the same as
    the vehicle pairs of `overlapping_pairs` at one step."""
    xy = np.asarray(xy, np.float64)
    heading = np.asarray(heading, np.float64)
    is_vehicle = np.asarray(is_vehicle, bool)
    if xy.shape[0] < 2:
        return np.zeros((0, 2), np.int64)
    half_l, half_w = 0.5 * VEHICLE_LENGTH + 0.0, 0.5 * VEHICLE_WIDTH + 0.0
    reach = 2.0 * float(np.hypot(half_l, half_w)) + _EPS
    a, b = _close_pairs(xy, np.zeros(xy.shape[0], np.int64), reach)
    some_vehicle = is_vehicle[a] | is_vehicle[b]
    a, b = a[some_vehicle], b[some_vehicle]
    hit = _pair_hits(
        xy, a, b, heading[a], heading[b], is_vehicle[a], is_vehicle[b], half_l, half_w, PEDESTRIAN_RADIUS + 0.0
    )
    i, j = np.minimum(a[hit], b[hit]), np.maximum(a[hit], b[hit])
    order = np.lexsort((j, i))
    return np.column_stack([i[order], j[order]]).astype(np.int64)
