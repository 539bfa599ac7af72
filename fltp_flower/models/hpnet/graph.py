"""Vectorised edge lists of the HPNet backbone (the official `dense_to_sparse` masks, without dense masks).

Node numbering: agent-step s = i·H + t (N agents, H historical steps); query q = s·K + k (K modes), the
order of the official [N, H, K] flattening. Every edge list is (2, E) long with row 0 = source and
row 1 = destination; "step" edges are shared by the K modes of their endpoints.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from fltp_flower.models.hpnet.geometry import block_pairs


def temporal_pairs(num_steps: int, min_gap: int, max_gap: int, device: torch.device) -> torch.Tensor:
    """(2, P) step pairs (t', t) with min_gap <= t − t' <= max_gap, t', t in [0, num_steps)."""
    src, dst = torch.meshgrid(
        torch.arange(num_steps, device=device), torch.arange(num_steps, device=device), indexing="ij"
    )
    gap = dst - src
    keep = (gap >= min_gap) & (gap <= max_gap)
    return torch.stack([src[keep], dst[keep]])


@dataclass
class StepEdges:
    """Edges between agent-steps (shared by the modes), filtered by visibility only.

    temporal: (i, t') -> (i, t), 0 <= t − t' <= pos_duration (t2m; source is the agent state).
    history: (i, t') -> (i, t), 0 < t − t' <= pred_duration (m2m_h).
    agent: (j, t) -> (i, t), j != i in the same scene (m2m_a, before the distance cut).
    """

    temporal: torch.Tensor
    history: torch.Tensor
    agent: torch.Tensor


def step_edges(
    valid: torch.Tensor, agent_ptr: torch.Tensor, pos_duration: int, pred_duration: int
) -> StepEdges:
    """valid: (N, H) bool query/state visibility; agent_ptr: (B + 1,) agents per scene."""
    num_agents, num_steps = valid.shape
    device = valid.device
    flat_valid = valid.reshape(-1)
    agent_rows = torch.arange(num_agents, device=device).unsqueeze(1) * num_steps

    def within_agents(pairs: torch.Tensor) -> torch.Tensor:
        src = (agent_rows + pairs[0]).reshape(-1)
        dst = (agent_rows + pairs[1]).reshape(-1)
        keep = flat_valid[src] & flat_valid[dst]
        return torch.stack([src[keep], dst[keep]])

    temporal = within_agents(temporal_pairs(num_steps, 0, pos_duration, device))
    history = within_agents(temporal_pairs(num_steps, 1, pred_duration, device))
    src_agent, dst_agent = block_pairs(agent_ptr, agent_ptr)
    distinct = src_agent != dst_agent
    src_agent, dst_agent = src_agent[distinct], dst_agent[distinct]
    steps = torch.arange(num_steps, device=device)
    src = (src_agent.unsqueeze(1) * num_steps + steps).reshape(-1)
    dst = (dst_agent.unsqueeze(1) * num_steps + steps).reshape(-1)
    keep = flat_valid[src] & flat_valid[dst]
    return StepEdges(temporal, history, torch.stack([src[keep], dst[keep]]))


def expand_modes(edges: torch.Tensor, num_modes: int, source_has_modes: bool = True) -> torch.Tensor:
    """Step edges (2, E) -> query edges (2, E·K), mode k to mode k (source kept when it has no modes)."""
    modes = torch.arange(num_modes, device=edges.device)
    dst = (edges[1].unsqueeze(1) * num_modes + modes).reshape(-1)
    if source_has_modes:
        src = (edges[0].unsqueeze(1) * num_modes + modes).reshape(-1)
    else:
        src = edges[0].unsqueeze(1).expand(-1, num_modes).reshape(-1)
    return torch.stack([src, dst])


def mode_edges(valid: torch.Tensor, num_modes: int) -> torch.Tensor:
    """(2, E) query edges (s, k') -> (s, k), k' != k, for every valid agent-step s (valid (N·H,) bool)."""
    steps = torch.nonzero(valid, as_tuple=True)[0]
    src_k, dst_k = torch.meshgrid(
        torch.arange(num_modes, device=valid.device), torch.arange(num_modes, device=valid.device), indexing="ij"
    )
    off = src_k != dst_k
    src = (steps.unsqueeze(1) * num_modes + src_k[off]).reshape(-1)
    dst = (steps.unsqueeze(1) * num_modes + dst_k[off]).reshape(-1)
    return torch.stack([src, dst])


def lane_edges(
    lane_pos: torch.Tensor,
    lane_visible: torch.Tensor,
    lane_ptr: torch.Tensor,
    node_pos: torch.Tensor,
    node_valid: torch.Tensor,
    node_ptr: torch.Tensor,
    radius: float,
) -> torch.Tensor:
    """(2, E) lane -> node edges in the same scene, lane visible, node valid, distance < radius."""
    src, dst = block_pairs(lane_ptr, node_ptr)
    keep = lane_visible[src] & node_valid[dst]
    src, dst = src[keep], dst[keep]
    near = torch.linalg.vector_norm(lane_pos[src] - node_pos[dst], dim=-1) < radius
    return torch.stack([src[near], dst[near]])


def within_radius(edges: torch.Tensor, pos: torch.Tensor, radius: float) -> torch.Tensor:
    """Edges whose endpoints (rows of pos (M, 2)) are closer than radius."""
    near = torch.linalg.vector_norm(pos[edges[0]] - pos[edges[1]], dim=-1) < radius
    return edges[:, near]
