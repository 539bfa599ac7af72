"""Scene -> HiVT sample (official `process_argoverse` fields, vectorised numpy) and the HiVT batch collate.

A sample is one scene's fields in the scene frame (origin = AV at step 19, x axis = AV heading 18->19):
N agents (tracks seen in the first 20 steps), L lane vectors, E_al lane->agent pairs.

    x [N,20,2] f32, positions [N,50,2] f32, y [N,30,2] f32, padding_mask [N,50] bool, bos_mask [N,20] bool,
    rotate_angles [N] f32, lane_vectors [L,2] f32, lane_positions [L,2] f32 (start points; extra),
    is_intersections / turn_directions / traffic_controls [L] u8, lane_actor_index [2,E_al] i32
    (row 0 lane vector, row 1 agent), lane_actor_vectors [E_al,2] f32, origin [2] f32 (city frame),
    theta f32, av_index / agent_index / num_nodes int, seq_id / city str.

`edge_index` (all ordered agent pairs) is a pure function of N, so samples do not store it: `collate_hivt`
builds it. Deviations from the official code, all deliberate: lanes keep the order of `scene.lanes` (the
official iterates a Python set); the lane bounding boxes are computed from the centerlines as argoverse's
hallucinated lane polygons (centerline +- 1.9 m along the normal) without its duplicate-point removal;
arithmetic is float64, cast to float32 at the end; a scene without lanes yields L = 0 (the official crashes).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fltp_flower.data.errors import DataError
from fltp_flower.data.scene import FUTURE_STEPS, HISTORICAL_STEPS, NUM_STEPS, LaneMap, Scene

FEATURE_VERSION = "1"
LANE_HALF_WIDTH = 1.9  # argoverse `centerline_to_polygon`: 3.8 m lanes, 1.9 m each side

Sample = dict[str, Any]


def rotation_matrix(theta: np.ndarray) -> np.ndarray:
    """[[cos, -sin], [sin, cos]] for each angle: (...,) -> (..., 2, 2). Row vectors `v @ R` rotate by -theta."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _padded_tracks(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Scene tracks padded (or cut) to 50 steps: positions (N,50,2) f64, valid (N,50) bool."""
    pos = np.asarray(scene.positions, dtype=np.float64)
    valid = np.asarray(scene.valid, dtype=bool)
    if pos.ndim != 3 or pos.shape[2] != 2 or valid.shape != pos.shape[:2]:
        raise DataError(scene.source, f"positions {pos.shape} / valid {valid.shape} are not (N,T,2) / (N,T)")
    t = pos.shape[1]
    if t < HISTORICAL_STEPS:
        raise DataError(scene.source, f"{t} timestamps, need at least {HISTORICAL_STEPS}")
    if t >= NUM_STEPS:
        return pos[:, :NUM_STEPS], valid[:, :NUM_STEPS]
    pad = NUM_STEPS - t  # test split: no future -> padded (masked) steps
    return (np.concatenate([pos, np.zeros((pos.shape[0], pad, 2))], 1),
            np.concatenate([valid, np.zeros((valid.shape[0], pad), bool)], 1))


def _last_two_valid(valid_hist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the last and second-to-last valid step per row of (N,T) bool; -1 where none."""
    steps = np.arange(valid_hist.shape[1])
    last = np.where(valid_hist, steps, -1).max(1)
    prev = np.where(valid_hist & (steps < last[:, None]), steps, -1).max(1)
    return last, prev


def _stack(centerlines: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray]:
    """All centerline points (P,2) f64 and the point count per lane (L,) int64."""
    counts = np.fromiter(map(len, centerlines), np.int64, len(centerlines))
    if counts.sum() == 0:
        return np.zeros((0, 2)), counts
    return np.concatenate(centerlines)[:, :2].astype(np.float64, copy=False), counts


def _point_bboxes(pts: np.ndarray, counts: np.ndarray, half_width: float) -> np.ndarray:
    """Boxes (L,4) [xmin, ymin, xmax, ymax] of lane polygons (centerline +- half_width·normal); counts >= 1."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ends = starts + counts - 1
    lane = np.repeat(np.arange(counts.size), counts)
    i = np.arange(pts.shape[0])
    tangent = pts[np.minimum(i + 1, ends[lane])] - pts[np.maximum(i - 1, starts[lane])]  # np.gradient direction
    norm = np.sqrt((tangent**2).sum(1, keepdims=True))
    margin = half_width * np.abs(tangent[:, ::-1]) / np.where(norm > 0, norm, 1.0)  # |(-ty, tx)| / |t|
    lo = np.minimum.reduceat(pts - margin, starts, axis=0)
    hi = np.maximum.reduceat(pts + margin, starts, axis=0)
    return np.concatenate([lo, hi], axis=1)


def lane_bboxes(centerlines: tuple[np.ndarray, ...], half_width: float = LANE_HALF_WIDTH) -> np.ndarray:
    """Axis-aligned boxes (L,4) [xmin, ymin, xmax, ymax] of the lane polygons, as argoverse's halluc table."""
    pts, counts = _stack(centerlines)
    if (counts == 0).any():
        raise ValueError("a lane centerline has no points")
    return _point_bboxes(pts, counts, half_width) if counts.size else np.zeros((0, 4))


def _select_lanes(pts: np.ndarray, counts: np.ndarray, queries: np.ndarray, radius: float) -> np.ndarray:
    """(L,) bool: lane has >= 2 points and its box overlaps a square of half-size `radius` around a query."""
    usable = counts >= 2
    selected = np.zeros(counts.size, bool)
    if queries.shape[0] == 0 or not usable.any():
        return selected
    keep_pts = np.repeat(usable, counts)
    box = _point_bboxes(pts[keep_pts], counts[usable], LANE_HALF_WIDTH)  # (L',4)
    qx, qy = queries[:, 0][None, :], queries[:, 1][None, :]
    hit = ((box[:, 0:1] <= qx + radius) & (box[:, 2:3] >= qx - radius)
           & (box[:, 1:2] <= qy + radius) & (box[:, 3:4] >= qy - radius))  # (L', Q), closed intervals
    selected[usable] = hit.any(1)
    return selected


def _lane_features(lanes: LaneMap, queries: np.ndarray, radius: float, origin: np.ndarray, rot: np.ndarray
                   ) -> dict[str, np.ndarray]:
    """Vectors (successive centerline differences, scene frame) of the lanes selected around `queries`."""
    pts, counts = _stack(lanes.centerlines)
    selected = _select_lanes(pts, counts, queries, radius)
    point_lane = np.repeat(np.arange(counts.size), counts)
    is_last = np.zeros(pts.shape[0], bool)
    is_last[(np.cumsum(counts) - 1)[counts > 0]] = True
    starts = np.flatnonzero(np.repeat(selected, counts) & ~is_last)  # lane-major, map order
    lane = point_lane[starts]
    begin = (pts[starts] - origin) @ rot
    return {
        "lane_vectors": (pts[starts + 1] - origin) @ rot - begin,
        "lane_positions": begin,
        "is_intersections": lanes.is_intersection[lane].astype(np.uint8),
        "turn_directions": lanes.turn_direction[lane].astype(np.uint8),
        "traffic_controls": lanes.has_traffic_control[lane].astype(np.uint8),
    }


def hivt_sample(scene: Scene, local_radius: float = 50.0) -> Sample:
    """One scene's HiVT fields (see module docstring), as the official Argoverse v1 preprocessing."""
    pos_city, valid = _padded_tracks(scene)
    rows = np.flatnonzero(valid[:, :HISTORICAL_STEPS].any(1))  # tracks seen in the history, original order
    where = {int(r): i for i, r in enumerate(rows)}
    if scene.av_index not in where or scene.agent_index not in where:
        raise DataError(scene.source, "the AV or the AGENT track is not seen in the first 20 steps")
    av, agent = where[scene.av_index], where[scene.agent_index]
    pos_city, valid = pos_city[rows], valid[rows]
    if not (valid[av, HISTORICAL_STEPS - 2] and valid[av, HISTORICAL_STEPS - 1]):
        raise DataError(scene.source, "the AV track is missing at step 18 or 19 (needed for the scene frame)")
    n, h = rows.size, HISTORICAL_STEPS

    origin = pos_city[av, h - 1]
    heading = origin - pos_city[av, h - 2]
    theta = float(np.arctan2(heading[1], heading[0]))
    rot = rotation_matrix(np.float64(theta))
    pos = np.where(valid[..., None], (pos_city - origin) @ rot, 0.0)  # (N,50,2) scene frame

    padding_mask = ~valid
    last, prev = _last_two_valid(valid[:, :h])
    moving = prev >= 0  # at least two historical steps
    padding_mask[~moving | padding_mask[:, h - 1], h:] = True
    head = pos[np.arange(n), np.maximum(last, 0)] - pos[np.arange(n), np.maximum(prev, 0)]
    rotate_angles = np.where(moving, np.arctan2(head[:, 1], head[:, 0]), 0.0)

    bos_mask = np.zeros((n, h), bool)
    bos_mask[:, 0] = valid[:, 0]
    bos_mask[:, 1:] = ~valid[:, : h - 1] & valid[:, 1:h]
    x = np.zeros((n, h, 2))
    x[:, 1:] = np.where((valid[:, : h - 1] & valid[:, 1:h])[..., None], pos[:, 1:h] - pos[:, : h - 1], 0.0)
    y = np.where((~padding_mask[:, h:])[..., None], pos[:, h:] - pos[:, h - 1 : h], 0.0)

    at_19 = np.flatnonzero(valid[:, h - 1])
    lanes = _lane_features(scene.lanes, pos_city[at_19, h - 1], local_radius, origin, rot)
    diff = lanes["lane_positions"][:, None, :] - pos[at_19, h - 1][None, :, :]  # (L, A19, 2)
    near = (diff**2).sum(-1) < local_radius**2  # same pairs as norm < radius, without the sqrt
    lane_i, agent_j = np.nonzero(near)  # lane-major, like the official product(lanes, agents)

    f32 = np.float32
    return {
        "x": x.astype(f32), "positions": pos.astype(f32), "y": y.astype(f32),
        "padding_mask": padding_mask, "bos_mask": bos_mask, "rotate_angles": rotate_angles.astype(f32),
        "lane_vectors": lanes["lane_vectors"].astype(f32), "lane_positions": lanes["lane_positions"].astype(f32),
        "is_intersections": lanes["is_intersections"], "turn_directions": lanes["turn_directions"],
        "traffic_controls": lanes["traffic_controls"],
        "lane_actor_index": np.stack([lane_i, at_19[agent_j]]).astype(np.int32),
        "lane_actor_vectors": diff[lane_i, agent_j].astype(f32),
        "origin": origin.astype(f32), "theta": f32(theta),
        "av_index": av, "agent_index": agent, "num_nodes": int(n),
        "seq_id": str(scene.seq_id), "city": str(scene.city),
    }


_PAIRS: dict[int, np.ndarray] = {}


def ordered_pairs(n: int) -> np.ndarray:
    """All ordered pairs (i, j), i != j, of n nodes in `itertools.permutations` order: (2, n(n-1)) int64."""
    if n not in _PAIRS:
        i, j = np.repeat(np.arange(n), n), np.tile(np.arange(n), n)
        _PAIRS[n] = np.stack([i[i != j], j[i != j]])
    return _PAIRS[n]


_AGENT_FIELDS = ("x", "positions", "y", "padding_mask", "bos_mask", "rotate_angles")
_LANE_FIELDS = ("lane_vectors", "is_intersections", "turn_directions", "traffic_controls")


def collate_hivt(samples: list[Sample]) -> dict[str, torch.Tensor | list | int]:
    """Concatenate B samples into the HiVT batch contract (indices offset like PyG batching)."""
    if not samples:
        raise ValueError("collate_hivt needs at least one sample")
    n = np.array([s["num_nodes"] for s in samples], dtype=np.int64)
    n_lane = np.array([len(s["lane_vectors"]) for s in samples], dtype=np.int64)
    agent_off = np.concatenate([[0], np.cumsum(n)[:-1]])
    lane_off = np.concatenate([[0], np.cumsum(n_lane)[:-1]])
    cat = {k: torch.from_numpy(np.concatenate([s[k] for s in samples])) for k in _AGENT_FIELDS + _LANE_FIELDS}
    edge_index = np.concatenate([ordered_pairs(int(k)) + o for k, o in zip(n, agent_off)], axis=1)
    lane_actor = np.concatenate(
        [s["lane_actor_index"].astype(np.int64) + np.array([[lo], [ao]]) for s, lo, ao in
         zip(samples, lane_off, agent_off)], axis=1)
    return {
        **cat,
        "edge_index": torch.from_numpy(edge_index),
        "lane_actor_index": torch.from_numpy(lane_actor),
        "lane_actor_vectors": torch.from_numpy(np.concatenate([s["lane_actor_vectors"] for s in samples])),
        "av_index": torch.from_numpy(np.array([s["av_index"] for s in samples], np.int64) + agent_off),
        "agent_index": torch.from_numpy(np.array([s["agent_index"] for s in samples], np.int64) + agent_off),
        "origin": torch.from_numpy(np.stack([s["origin"] for s in samples]).astype(np.float32)),
        "theta": torch.tensor([float(s["theta"]) for s in samples], dtype=torch.float32),
        "batch": torch.from_numpy(np.repeat(np.arange(len(samples)), n)),
        "num_nodes": int(n.sum()),
        "num_graphs": len(samples),
        "seq_id": [s["seq_id"] for s in samples],
        "city": [s["city"] for s in samples],
    }


def constant_velocity_prediction(batch: dict[str, Any]) -> torch.Tensor:
    """Constant-velocity baseline [N,30,2] in each agent's frame, relative to its step-19 position.

    Velocity = difference of the last two valid historical positions over their step gap (0 with fewer
    than two); rotated by `rotate_angles` like the model's outputs (`v @ R_i`)."""
    pos = batch["positions"][:, :HISTORICAL_STEPS].double()
    valid = ~batch["padding_mask"][:, :HISTORICAL_STEPS]
    steps = torch.arange(HISTORICAL_STEPS)
    last = torch.where(valid, steps, -1).max(1).values
    prev = torch.where(valid & (steps < last[:, None]), steps, -1).max(1).values
    rows = torch.arange(pos.shape[0])
    gap = (last - prev).clamp(min=1).unsqueeze(-1).double()
    vel = (pos[rows, last.clamp(min=0)] - pos[rows, prev.clamp(min=0)]) / gap
    vel = torch.where((prev >= 0).unsqueeze(-1), vel, torch.zeros_like(vel))
    ahead = torch.arange(1, FUTURE_STEPS + 1, dtype=torch.float64)
    pred = vel[:, None, :] * ahead[None, :, None]  # scene frame
    angle = batch["rotate_angles"].double()
    c, s = torch.cos(angle), torch.sin(angle)
    rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # (N,2,2)
    return torch.bmm(pred, rot).float()
