"""Scene views for the run's Rerun recording: what is drawn per scene, built from a feature sample, the
target-frame -> scene-frame transform, uncertainty ellipses, and the seeded choice of recorded scenes.

A view is in its sample's own frame, y-up, metres: the HiVT scene frame (origin = AV at step 19, x = AV
heading), or for HPNet samples the city frame translated by the sample's `origin`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from itertools import pairwise
from typing import Any

import numpy as np

from fltp_flower.data.partition import STRATA
from fltp_flower.data.scene import HISTORICAL_STEPS as HIST

ELLIPSE_STEPS = (9, 19, 29)  # t = 1 s, 2 s, 3 s into the future


def _rot(heading: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    return np.array([[c, -s], [s, c]])


def target_to_scene(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """Points (..., 2) in the target agent's frame (as TargetPrediction) -> the scene view's frame:
    origin + R(heading) p. Inverse of both models' `(q - origin) @ R(heading)`."""
    return np.asarray(points, np.float64) @ _rot(float(heading)).T + np.asarray(origin, np.float64)


def ellipse_strips(center: np.ndarray, half: np.ndarray, heading: float, segments: int = 16) -> np.ndarray:
    """Closed ellipses (M, segments+1, 2): centres (M,2) in the scene frame, half-axes (M,2) along the target
    frame's axes, which is rotated by `heading`."""
    phi = np.linspace(0.0, 2 * np.pi, segments + 1)
    unit = np.stack([np.cos(phi), np.sin(phi)], -1)  # (S+1, 2)
    local = unit[None] * np.asarray(half, np.float64)[:, None, :]
    return local @ _rot(float(heading)).T + np.asarray(center, np.float64)[:, None, :]


def _lane_polylines_hivt(sample: Mapping[str, Any]) -> list[np.ndarray]:
    """Chain HiVT lane vectors (lane-major) into polylines: a new line starts where a vector does not begin
    at the previous one's end."""
    start = np.asarray(sample["lane_positions"], np.float64).reshape(-1, 2)
    end = start + np.asarray(sample["lane_vectors"], np.float64).reshape(-1, 2)
    if len(start) == 0:
        return []
    breaks = np.flatnonzero(np.linalg.norm(start[1:] - end[:-1], axis=1) > 1e-3) + 1
    bounds = np.concatenate([[0], breaks, [len(start)]])
    return [np.concatenate([start[a:b], end[b - 1 : b]]) for a, b in pairwise(bounds)]


def _lane_polylines_hpnet(sample: Mapping[str, Any]) -> list[np.ndarray]:
    mid = np.asarray(sample["centerline_position"], np.float64).reshape(-1, 2)
    heading = np.asarray(sample["centerline_heading"], np.float64)
    half = (
        0.5
        * np.asarray(sample["centerline_length"], np.float64)[:, None]
        * np.stack([np.cos(heading), np.sin(heading)], -1)
    )
    lane = np.asarray(sample["centerline_to_lane_edge_index"])[1]
    out = []
    for lane_id in np.unique(lane):
        rows = np.flatnonzero(lane == lane_id)
        out.append(np.concatenate([mid[rows] - half[rows], mid[rows[-1:]] + half[rows[-1:]]]))
    return out


def scene_view_from_sample(sample: Mapping[str, Any], stratum: str) -> dict[str, Any]:
    """What the recorder draws for one scene, from a HiVT (or HPNet) feature sample, in its frame (y-up).

    Keys: seq_id, stratum, lanes [list of (P,2)], agent_histories [list of (T_i,2)], agent_positions (A,2),
    target_history (H,2), target_future (F,2) (valid steps only), target_origin (2,) = the focal agent's
    step-19 position, target_heading (its frame's angle; `target_to_scene` maps predictions)."""
    if "positions" in sample:  # HiVT
        pos = np.asarray(sample["positions"], np.float64)
        valid = ~np.asarray(sample["padding_mask"], bool)
        heading = float(np.asarray(sample["rotate_angles"])[int(sample["agent_index"])])
        lanes = _lane_polylines_hivt(sample)
    else:  # HPNet
        pos = np.asarray(sample["agent_position"], np.float64)
        valid = np.asarray(sample["agent_visible_mask"], bool)
        heading = float(np.asarray(sample["agent_heading"])[int(sample["agent_index"]), HIST - 1])
        lanes = _lane_polylines_hpnet(sample)
    target = int(sample["agent_index"])
    others = [i for i in range(pos.shape[0]) if i != target and valid[i, :HIST].any()]
    last = [int(np.flatnonzero(valid[i, :HIST])[-1]) for i in others]
    return {
        "seq_id": str(sample["seq_id"]),
        "stratum": str(stratum),
        "lanes": lanes,
        "agent_histories": [pos[i, :HIST][valid[i, :HIST]] for i in others],
        "agent_positions": np.array([pos[i, t] for i, t in zip(others, last)]).reshape(-1, 2),
        "target_history": pos[target, :HIST][valid[target, :HIST]],
        "target_future": pos[target, HIST:][valid[target, HIST:]],
        "target_origin": pos[target, HIST - 1].copy(),
        "target_heading": heading,
    }


JUNCTION_REACH_M = 3.0  # a focal future this close to an intersection lane point drives through the junction


def through_junction(sample: Mapping[str, Any]) -> bool:
    """Whether the focal agent's ground-truth future (steps 20..49, valid ones) passes within
    JUNCTION_REACH_M of a point of an intersection lane, from a HiVT or HPNet feature sample."""
    target = int(sample["agent_index"])
    if "positions" in sample:  # HiVT: lane vectors with their start points, one flag per vector
        future = np.asarray(sample["positions"], np.float64)[target, HIST:]
        future = future[~np.asarray(sample["padding_mask"], bool)[target, HIST:]]
        flag = np.asarray(sample["is_intersections"], bool).reshape(-1)
        start = np.asarray(sample["lane_positions"], np.float64).reshape(-1, 2)[flag]
        points = np.concatenate([start, start + np.asarray(sample["lane_vectors"], np.float64).reshape(-1, 2)[flag]])
    else:  # HPNet: centerline vector midpoints, flagged through their lane
        future = np.asarray(sample["agent_position"], np.float64)[target, HIST:]
        future = future[np.asarray(sample["agent_visible_mask"], bool)[target, HIST:]]
        lane = np.asarray(sample["centerline_to_lane_edge_index"])[1]
        flag = np.asarray(sample["lane_is_intersection"], bool)[lane]
        points = np.asarray(sample["centerline_position"], np.float64).reshape(-1, 2)[flag]
    if future.shape[0] == 0 or points.shape[0] == 0:
        return False
    gaps = np.linalg.norm(future[:, None] - points[None], axis=2)  # (F, P)
    return bool(gaps.min() <= JUNCTION_REACH_M)


def pick_scenes(
    val_samples: Sequence[Mapping[str, Any]], strata: Sequence[str], count: int, seed: int
) -> list[int]:
    """`count` indices into `val_samples`, taken in turn from H, M, E (each stratum shuffled by `seed`), so
    the set spans the strata and the recording opens on a Hard scene; the first Hard scene whose focal agent
    drives through a junction (`through_junction`), if any, comes first. Fewer when there are fewer samples.
    Same inputs -> same indices."""
    if len(strata) != len(val_samples):
        raise ValueError(f"{len(strata)} strata for {len(val_samples)} samples")
    rng = np.random.default_rng(seed)
    queues = [list(rng.permutation([i for i, s in enumerate(strata) if s == st])) for st in STRATA]
    queues.append(list(rng.permutation([i for i, s in enumerate(strata) if s not in STRATA])))
    queues = [queues[2], queues[1], queues[0], queues[3]]  # H, M, E, then unlabelled
    hard = queues[0]
    junction = next((i for i in hard if through_junction(val_samples[i])), None) if count else None
    if junction is not None:
        hard.remove(junction)
        hard.insert(0, junction)
    picked: list[int] = []
    while len(picked) < count and any(queues):
        for q in queues:
            if q and len(picked) < count:
                picked.append(int(q.pop(0)))
    return picked
