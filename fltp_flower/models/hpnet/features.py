"""Scene -> HPNet sample (the official HeteroData fields of HPNet-Argoverse, as flat numpy arrays) + collate.

Sample keys (N agents seen in the 20 historical steps, L lanes, C centerline vectors, E_* lane edges):
    agent_position (N, 50, 2) f32   positions minus `origin` (0 where invisible)
    agent_visible_mask (N, 50) bool
    agent_heading (N, 20) f32       direction of the displacement into each step
    agent_length (N, 20) f32        length of that displacement (0 where not both steps visible)
    agent_index int                 row of the target ("AGENT") track
    lane_position (L, 2) f32        centerline point ⌊(P−1)/2⌋;  lane_heading (L,) towards the next point
    lane_length (L,) f32            polyline length; lane_is_intersection / lane_turn_direction /
    lane_traffic_control (L,) uint8; lane_visible_mask (L,) bool (all True unless occluded)
    centerline_position (C, 2) f32  vector midpoints; centerline_heading (C,), centerline_length (C,)
    centerline_to_lane_edge_index (2, C) int64; lane_{adjacent,predecessor,successor}_edge_index (2, E) int64
        (row 0 = the neighbour / predecessor / successor lane, row 1 = the lane itself, as official)
    origin (2,) f64 city-frame point subtracted from every position; seq_id str

Deviations from the official features (documented choices):
* Positions are translated by `origin` (the target's last observed position) for float32 precision; the
  model is translation invariant so this only changes rounding.
* All lanes of `scene.lanes` are used (the reader already chose the lanes near the scene).
* `heading_fill="carry"` (default): a step whose displacement is undefined (step 0, after a gap, or a
  zero-length move) takes the nearest defined heading of the same track, which keeps the model rotation
  invariant. `heading_fill="zero"` reproduces the official features exactly (heading 0 there).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from fltp_flower.data.errors import DataError
from fltp_flower.data.scene import FUTURE_STEPS, HISTORICAL_STEPS, NUM_STEPS, Scene

FEATURE_VERSION = "1"
_EDGE_KEYS = ("lane_adjacent_edge_index", "lane_predecessor_edge_index", "lane_successor_edge_index")
_MIN_MOVE = 1e-6  # m; a shorter displacement has no defined heading under heading_fill="carry"


def _agent_fields(scene: Scene, heading_fill: str) -> dict[str, np.ndarray]:
    if scene.positions.shape[1:] != (NUM_STEPS, 2) or scene.valid.shape != scene.positions.shape[:2]:
        raise DataError(scene.source, f"expected positions (N, {NUM_STEPS}, 2), got {scene.positions.shape}")
    keep = np.flatnonzero(scene.valid[:, :HISTORICAL_STEPS].any(axis=1))
    if scene.agent_index not in keep or not scene.valid[scene.agent_index, HISTORICAL_STEPS - 1]:
        raise DataError(scene.source, "target agent is not observed at the last historical step")
    visible = scene.valid[keep].astype(bool)
    origin = scene.positions[scene.agent_index, HISTORICAL_STEPS - 1].astype(np.float64)
    position = np.where(visible[..., None], scene.positions[keep] - origin, 0.0)
    motion = position[:, 1:HISTORICAL_STEPS] - position[:, : HISTORICAL_STEPS - 1]
    both = visible[:, 1:HISTORICAL_STEPS] & visible[:, : HISTORICAL_STEPS - 1]
    length = np.zeros((len(keep), HISTORICAL_STEPS))
    heading = np.zeros((len(keep), HISTORICAL_STEPS))
    length[:, 1:] = np.where(both, np.linalg.norm(motion, axis=-1), 0.0)
    heading[:, 1:] = np.where(both, np.arctan2(motion[..., 1], motion[..., 0]), 0.0)
    if heading_fill == "carry":
        defined = np.zeros_like(heading, dtype=bool)
        defined[:, 1:] = both & (length[:, 1:] > _MIN_MOVE)
        steps = np.arange(HISTORICAL_STEPS)
        last = np.maximum.accumulate(np.where(defined, steps, -1), axis=1)  # latest defined step <= t
        first = np.argmax(defined, axis=1)  # earliest defined step (0 if none)
        source = np.where(last >= 0, last, first[:, None])
        heading = np.where(defined.any(axis=1, keepdims=True), np.take_along_axis(heading, source, 1), 0.0)
    elif heading_fill != "zero":
        raise ValueError(f"heading_fill must be 'carry' or 'zero', got {heading_fill!r}")
    return {
        "agent_position": position.astype(np.float32),
        "agent_visible_mask": visible,
        "agent_heading": heading.astype(np.float32),
        "agent_length": length.astype(np.float32),
        "agent_index": np.int64(np.flatnonzero(keep == scene.agent_index)[0]),
        "origin": origin,
    }


def _lane_edges(ids: np.ndarray, related: list[tuple[int, ...]]) -> np.ndarray:
    """(2, E) edges related-lane row -> lane row, for the related ids present among `ids`."""
    counts = np.array([len(r) for r in related], dtype=np.int64)
    flat = np.array([x for r in related for x in r], dtype=np.int64)
    dst = np.repeat(np.arange(len(related), dtype=np.int64), counts)
    order = np.argsort(ids, kind="stable")
    pos = np.clip(np.searchsorted(ids[order], flat), 0, max(len(ids) - 1, 0))
    found = (ids[order][pos] == flat) if len(ids) else np.zeros(0, bool)
    return np.stack([order[pos][found], dst[found]]).astype(np.int64).reshape(2, -1)


def _lane_fields(scene: Scene, origin: np.ndarray) -> dict[str, np.ndarray]:
    lanes = scene.lanes
    ids = np.asarray(lanes.lane_ids, dtype=np.int64)
    if len(np.unique(ids)) != len(ids):
        raise DataError(scene.source, "duplicate lane ids in the scene's lane map")
    lines = [np.asarray(c, dtype=np.float64)[:, :2] - origin for c in lanes.centerlines]
    num_vec = np.array([len(c) - 1 for c in lines], dtype=np.int64)
    if (num_vec < 1).any():
        bad = ids[np.flatnonzero(num_vec < 1)[0]]
        raise DataError(scene.source, f"lane {bad} has a centerline of fewer than 2 points")
    starts = np.concatenate([c[:-1] for c in lines]) if lines else np.zeros((0, 2))
    ends = np.concatenate([c[1:] for c in lines]) if lines else np.zeros((0, 2))
    vec = ends - starts
    c_len = np.linalg.norm(vec, axis=-1)
    lane_of_vec = np.repeat(np.arange(len(lines), dtype=np.int64), num_vec)
    mid = np.array([c[(len(c) - 1) // 2] for c in lines]).reshape(-1, 2)
    nxt = np.array([c[(len(c) - 1) // 2 + 1] for c in lines]).reshape(-1, 2)
    neighbours = [tuple(int(n) for n in (r, l) if n >= 0) for r, l in zip(lanes.right_neighbor, lanes.left_neighbor)]
    f32 = np.float32
    return {
        "lane_position": mid.astype(f32),
        "lane_heading": np.arctan2(nxt[:, 1] - mid[:, 1], nxt[:, 0] - mid[:, 0]).astype(f32),
        "lane_length": np.bincount(lane_of_vec, weights=c_len, minlength=len(lines)).astype(f32),
        "lane_is_intersection": np.asarray(lanes.is_intersection, dtype=np.uint8),
        "lane_turn_direction": np.asarray(lanes.turn_direction, dtype=np.uint8),
        "lane_traffic_control": np.asarray(lanes.has_traffic_control, dtype=np.uint8),
        "lane_visible_mask": np.ones(len(lines), dtype=bool),
        "centerline_position": ((starts + ends) / 2).astype(f32),
        "centerline_heading": np.arctan2(vec[:, 1], vec[:, 0]).astype(f32),
        "centerline_length": c_len.astype(f32),
        "centerline_to_lane_edge_index": np.stack([np.arange(len(lane_of_vec)), lane_of_vec]).astype(np.int64),
        "lane_adjacent_edge_index": _lane_edges(ids, neighbours),
        "lane_predecessor_edge_index": _lane_edges(ids, list(lanes.predecessors)),
        "lane_successor_edge_index": _lane_edges(ids, list(lanes.successors)),
    }


def hpnet_sample(scene: Scene, heading_fill: Literal["carry", "zero"] = "carry") -> dict:
    """The HPNet fields of one scene (see the module docstring for keys and shapes)."""
    sample = _agent_fields(scene, heading_fill)
    sample.update(_lane_fields(scene, sample["origin"]))
    sample["seq_id"] = scene.seq_id
    return sample


def augment(
    sample: dict,
    rng: np.random.Generator,
    flip_p: float = 0.5,
    agent_occlusion_ratio: float = 0.0,
    lane_occlusion_ratio: float = 0.0,
) -> dict:
    """The official training transforms (HorizontalFlip, AgentRandomOcclusion, LaneRandomOcclusion), seeded.

    Official training values: flip_p 0.5, agent 0.05, lane 0.2. Returns a new dict; `sample` is unchanged.
    """
    out = dict(sample)
    if rng.random() < flip_p:
        for prefix in ("agent", "lane", "centerline"):
            pos = out[f"{prefix}_position"].copy()
            pos[..., 0] = -pos[..., 0]
            out[f"{prefix}_position"] = pos
            heading = np.pi - out[f"{prefix}_heading"].astype(np.float64)
            out[f"{prefix}_heading"] = (-np.pi + (heading + np.pi) % (2 * np.pi)).astype(np.float32)
        out["origin"] = out["origin"] * np.array([-1.0, 1.0])
    if agent_occlusion_ratio > 0:
        visible = out["agent_visible_mask"].copy()
        rows, cols = np.nonzero(visible[:, :HISTORICAL_STEPS])
        chosen = rng.permutation(len(rows))[: int(len(rows) * agent_occlusion_ratio)]
        visible[rows[chosen], cols[chosen]] = False
        out["agent_visible_mask"] = visible
    if lane_occlusion_ratio > 0:
        num_lanes = len(out["lane_length"])
        hidden = rng.permutation(num_lanes)[: int(num_lanes * lane_occlusion_ratio)]
        lane_visible = np.ones(num_lanes, dtype=bool)
        lane_visible[hidden] = False
        out["lane_visible_mask"] = lane_visible
        for key in _EDGE_KEYS:
            edges = out[key]
            out[key] = edges[:, lane_visible[edges[0]]]
    return out


def collate_hpnet(samples: list[dict]) -> dict:
    """Concatenate samples into one batch of torch tensors, offsetting every index.

    Adds agent_batch (N,), lane_batch (L,), agent_ptr / lane_ptr / centerline_ptr (B + 1,), num_graphs = B
    (the scene count the trainer weights losses by, as in HiVT's batches); agent_index becomes (B,) rows into the
    batch; origin (B, 2) float64; seq_id list[str].
    """
    n_agents = np.array([len(s["agent_position"]) for s in samples], dtype=np.int64)
    n_lanes = np.array([len(s["lane_length"]) for s in samples], dtype=np.int64)
    n_vecs = np.array([len(s["centerline_length"]) for s in samples], dtype=np.int64)
    ptrs = {name: np.concatenate([[0], np.cumsum(n)]) for name, n in
            (("agent", n_agents), ("lane", n_lanes), ("centerline", n_vecs))}
    batch: dict = {}
    skip = {"agent_index", "origin", "seq_id", "centerline_to_lane_edge_index", *_EDGE_KEYS}
    for key in samples[0]:
        if key not in skip:
            batch[key] = torch.from_numpy(np.concatenate([s[key] for s in samples]))
    c2l = [s["centerline_to_lane_edge_index"] + np.array([[ptrs["centerline"][b]], [ptrs["lane"][b]]])
           for b, s in enumerate(samples)]
    batch["centerline_to_lane_edge_index"] = torch.from_numpy(np.concatenate(c2l, axis=1))
    for key in _EDGE_KEYS:
        batch[key] = torch.from_numpy(np.concatenate(
            [s[key] + ptrs["lane"][b] for b, s in enumerate(samples)], axis=1).reshape(2, -1))
    batch["agent_index"] = torch.from_numpy(np.array([s["agent_index"] for s in samples]) + ptrs["agent"][:-1])
    for name in ("agent", "lane", "centerline"):
        batch[f"{name}_ptr"] = torch.from_numpy(ptrs[name])
    batch["agent_batch"] = torch.repeat_interleave(torch.arange(len(samples)), torch.from_numpy(n_agents))
    batch["lane_batch"] = torch.repeat_interleave(torch.arange(len(samples)), torch.from_numpy(n_lanes))
    batch["origin"] = torch.from_numpy(np.stack([s["origin"] for s in samples]))
    batch["seq_id"] = [s["seq_id"] for s in samples]
    batch["num_graphs"] = len(samples)
    return batch


def target_future(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Each scene's target-agent future in its frame at the last historical step (as `predict_target`).

    Returns y (B, 30, 2) (0 where invisible) and valid (B, 30) bool.
    """
    from fltp_flower.models.hpnet.geometry import to_local

    idx = batch["agent_index"]
    pos = batch["agent_position"][idx]
    last = HISTORICAL_STEPS - 1
    heading = batch["agent_heading"][idx, last]
    y = to_local(pos[:, HISTORICAL_STEPS:], pos[:, last : last + 1], heading[:, None])
    valid = batch["agent_visible_mask"][idx, HISTORICAL_STEPS : HISTORICAL_STEPS + FUTURE_STEPS]
    return torch.where(valid[..., None], y, torch.zeros_like(y)), valid
