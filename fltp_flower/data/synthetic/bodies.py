"""Bodies of road users and when two of them overlap: vehicles are oriented boxes, pedestrians discs."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

VEHICLE_LENGTH = 4.5  # m; bumper-to-bumper gap = centre distance - this
VEHICLE_WIDTH = 1.9  # m
PEDESTRIAN_RADIUS = 0.3  # m
_REACH = float(np.hypot(VEHICLE_LENGTH, VEHICLE_WIDTH))  # centres further apart never overlap


def _box_axes(heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit forward and left vectors (P, 2) of boxes with `heading` (P,)."""
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c, s], axis=1), np.stack([-s, c], axis=1)


def boxes_overlap(xy_a: np.ndarray, h_a: np.ndarray, xy_b: np.ndarray, h_b: np.ndarray,
                  margin: float = 0.0) -> np.ndarray:
    """(P,) bool: do vehicle boxes a and b (centres (P, 2), headings (P,)) overlap (separating axis test).

    `margin` grows every box by that much on each side; touching boxes do not overlap."""
    half = np.array([VEHICLE_LENGTH / 2 + margin, VEHICLE_WIDTH / 2 + margin])
    fa, la = _box_axes(h_a)
    fb, lb = _box_axes(h_b)
    d = xy_b - xy_a
    separated = np.zeros(xy_a.shape[0], bool)
    for axis in (fa, la, fb, lb):
        ra = half[0] * np.abs((fa * axis).sum(1)) + half[1] * np.abs((la * axis).sum(1))
        rb = half[0] * np.abs((fb * axis).sum(1)) + half[1] * np.abs((lb * axis).sum(1))
        separated |= np.abs((d * axis).sum(1)) >= ra + rb
    return ~separated


def disc_box_overlap(xy_disc: np.ndarray, xy_box: np.ndarray, h_box: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(P,) bool: does a pedestrian disc overlap a vehicle box."""
    f, left = _box_axes(h_box)
    d = xy_disc - xy_box
    local = np.stack([(d * f).sum(1), (d * left).sum(1)], axis=1)
    half = np.array([VEHICLE_LENGTH / 2 + margin, VEHICLE_WIDTH / 2 + margin])
    outside = np.maximum(np.abs(local) - half, 0.0)
    return np.linalg.norm(outside, axis=1) < PEDESTRIAN_RADIUS + margin


def overlapping(xy: np.ndarray, heading: np.ndarray, is_vehicle: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(P, 2) index pairs i < j of bodies (centres (N, 2), headings (N,), is_vehicle (N,)) that overlap:
    vehicle-vehicle and vehicle-pedestrian (pedestrians walk past each other)."""
    if xy.shape[0] < 2:
        return np.zeros((0, 2), np.int64)
    pairs = cKDTree(xy).query_pairs(_REACH + 2 * margin, output_type="ndarray")
    if pairs.shape[0] == 0:
        return np.zeros((0, 2), np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    vi, vj = is_vehicle[i], is_vehicle[j]
    hit = np.zeros(pairs.shape[0], bool)
    both = vi & vj
    if both.any():
        hit[both] = boxes_overlap(xy[i[both]], heading[i[both]], xy[j[both]], heading[j[both]], margin)
    mixed = vi != vj
    if mixed.any():
        box = np.where(vi[mixed], i[mixed], j[mixed])
        disc = np.where(vi[mixed], j[mixed], i[mixed])
        hit[mixed] = disc_box_overlap(xy[disc], xy[box], heading[box], margin)
    return np.sort(pairs[hit], axis=1)  # pedestrians pass each other: no walker-walker pairs
