"""HPNet backbone: dynamic prediction queries, spatio-temporal context, triple factorised attention,
proposal, anchor-based refinement and mode probabilities (official `modules/backbone.py`, same names).

Queries: one per (agent i, historical step t, mode k), initialised from `mode_tokens`; each lives in the
frame of agent i at step t (position, heading). Proposal stage: t2m (agent states at t' <= t within
pos_duration), l2m (lanes within l2a_radius), then num_attn_layers × [agent (a2a_radius), historical
prediction (0 < t − t' <= pred_duration), mode] attention. Refinement: detached proposal re-expressed in the
frame of its point at future step F//2 (heading from step F//2 − 1), embedded by `proposal_to_anchor`, the
same pipeline with separate attention weights (shared edge MLPs), `traj_refine` offsets.

Because every mode of an agent-step shares its position and heading in the proposal stage, proposal-stage
edge embeddings are computed once per agent-step edge and shared by the K modes (same maths, 1/K the work).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from fltp_flower.models.hpnet import graph
from fltp_flower.models.hpnet.geometry import (
    angle_and_length,
    relative_features,
    traj_to_global,
    traj_to_local,
)
from fltp_flower.models.hpnet.layers import GraphAttention, TwoLayerMLP


def _attn_stack(hidden_dim: int, num_heads: int, dropout: float, n: int, edge_attr: bool) -> nn.ModuleList:
    return nn.ModuleList(GraphAttention(hidden_dim, num_heads, dropout, edge_attr, True) for _ in range(n))


def _with_interval(features: torch.Tensor, interval: torch.Tensor) -> torch.Tensor:
    return torch.cat([features, interval.to(features.dtype).unsqueeze(-1)], dim=-1)


class Backbone(nn.Module):
    """(batch, lane embeddings (L, D)) -> dict of proposal / refined trajectories and probabilities.

    checkpoint_lanes: recompute the lane -> query attention (edge MLP included) in backward instead of
    storing its per-edge activations (same results; ~15 % less peak memory, ~30 % more time).
    """

    def __init__(
        self,
        hidden_dim: int,
        num_historical_steps: int,
        num_future_steps: int,
        pos_duration: int,
        pred_duration: int,
        a2a_radius: float,
        l2a_radius: float,
        num_attn_layers: int,
        num_modes: int,
        num_heads: int,
        dropout: float,
        checkpoint_lanes: bool = False,
        angle_cut_eps: float = 0.0,
    ) -> None:
        super().__init__()
        self.checkpoint_lanes = checkpoint_lanes
        self.angle_cut_eps = angle_cut_eps
        self.hidden_dim, self.num_modes = hidden_dim, num_modes
        self.num_historical_steps, self.num_future_steps = num_historical_steps, num_future_steps
        self.pos_duration, self.pred_duration = pos_duration, pred_duration
        self.a2a_radius, self.l2a_radius = a2a_radius, l2a_radius
        self.num_attn_layers = num_attn_layers
        d, h, p = hidden_dim, num_heads, dropout
        self.mode_tokens = nn.Embedding(num_modes, d)
        self.a_emb_layer = TwoLayerMLP(1, d, d)
        self.l2m_emb_layer = TwoLayerMLP(3, d, d)
        self.t2m_emb_layer = TwoLayerMLP(4, d, d)
        self.m2m_h_emb_layer = TwoLayerMLP(4, d, d)
        self.m2m_a_emb_layer = TwoLayerMLP(3, d, d)
        self.m2m_s_emb_layer = TwoLayerMLP(3, d, d)
        self.l2m_attn_layer = GraphAttention(d, h, p, True, False)
        self.t2m_attn_layer = GraphAttention(d, h, p, True, False)
        self.m2m_h_attn_layers = _attn_stack(d, h, p, num_attn_layers, True)
        self.m2m_a_attn_layers = _attn_stack(d, h, p, num_attn_layers, True)
        self.m2m_s_attn_layers = _attn_stack(d, h, p, num_attn_layers, False)
        self.traj_propose = TwoLayerMLP(d, d, num_future_steps * 2)
        self.proposal_to_anchor = TwoLayerMLP(num_future_steps * 2, d, d)
        self.l2n_attn_layer = GraphAttention(d, h, p, True, False)
        self.t2n_attn_layer = GraphAttention(d, h, p, True, False)
        self.n2n_h_attn_layers = _attn_stack(d, h, p, num_attn_layers, True)
        self.n2n_a_attn_layers = _attn_stack(d, h, p, num_attn_layers, True)
        self.n2n_s_attn_layers = _attn_stack(d, h, p, num_attn_layers, True)
        self.traj_refine = TwoLayerMLP(d, d, num_future_steps * 2)
        self.prob_decoder = TwoLayerMLP(d, d, 1)
        self.prob_norm = nn.Softmax(dim=-1)

    def _relative(self, src_pos: torch.Tensor, src_heading: torch.Tensor, dst_pos: torch.Tensor,
                  dst_heading: torch.Tensor) -> torch.Tensor:
        """`relative_features` with this model's branch cut (`angle_cut_eps`; 0 = official)."""
        return relative_features(src_pos, src_heading, dst_pos, dst_heading, cut_eps=self.angle_cut_eps)

    def _lane_attention(
        self, layer: GraphAttention, x_dst: torch.Tensor, edges: torch.Tensor, attr: torch.Tensor,
        l_src: torch.Tensor,
    ) -> torch.Tensor:
        def run(x_dst: torch.Tensor, attr: torch.Tensor, l_src: torch.Tensor) -> torch.Tensor:
            return layer(x_dst, edges, self.l2m_emb_layer(attr), x_src=l_src)

        if self.checkpoint_lanes and torch.is_grad_enabled() and self.training:
            return checkpoint(run, x_dst, attr, l_src, use_reentrant=False)
        return run(x_dst, attr, l_src)

    def forward(self, batch: dict[str, torch.Tensor], l_embs: torch.Tensor) -> dict[str, torch.Tensor]:
        """batch: collated features cropped to H = num_historical_steps (agent_position (N, H + F, 2), …).

        Returns traj_propose, traj_refine (N, H, K, F, 2) in the batch frame, prob (N, H, K),
        refine_embs (N, H, K, D), query_position (N, H, 2), query_heading (N, H), query_valid (N, H).
        """
        H, K, F, D = self.num_historical_steps, self.num_modes, self.num_future_steps, self.hidden_dim
        pos = batch["agent_position"][:, :H]  # (N, H, 2)
        heading = batch["agent_heading"]  # (N, H)
        valid = batch["agent_visible_mask"][:, :H]
        N = pos.shape[0]
        s_pos, s_heading, s_valid = pos.reshape(-1, 2), heading.reshape(-1), valid.reshape(-1)
        lane_pos, lane_heading = batch["lane_position"], batch["lane_heading"]
        lane_visible, lane_ptr = batch["lane_visible_mask"], batch["lane_ptr"]
        agent_ptr = batch["agent_ptr"]

        t_embs = self.a_emb_layer(batch["agent_length"].unsqueeze(-1)).reshape(N * H, 1, D)
        l_src = l_embs.unsqueeze(1)
        steps = torch.arange(H, device=pos.device)
        step_of = steps.repeat(N)  # step index of each agent-step node

        # ---- proposal stage: edges on agent-steps, shared by the K modes ----
        edges = graph.step_edges(valid, agent_ptr, self.pos_duration, self.pred_duration)
        t2m = edges.temporal
        t2m_attr = _with_interval(
            self._relative(s_pos[t2m[0]], s_heading[t2m[0]], s_pos[t2m[1]], s_heading[t2m[1]]),
            step_of[t2m[0]] - step_of[t2m[1]],
        )
        l2m = graph.lane_edges(lane_pos, lane_visible, lane_ptr, s_pos, s_valid, agent_ptr * H, self.l2a_radius)
        l2m_attr = self._relative(lane_pos[l2m[0]], lane_heading[l2m[0]], s_pos[l2m[1]], s_heading[l2m[1]])
        m2m_a = graph.within_radius(edges.agent, s_pos, self.a2a_radius)
        m2m_a_attr = self._relative(s_pos[m2m_a[0]], s_heading[m2m_a[0]], s_pos[m2m_a[1]], s_heading[m2m_a[1]])
        m2m_h = edges.history
        m2m_h_attr = _with_interval(
            self._relative(s_pos[m2m_h[0]], s_heading[m2m_h[0]], s_pos[m2m_h[1]], s_heading[m2m_h[1]]),
            step_of[m2m_h[0]] - step_of[m2m_h[1]],
        )
        m2m_s = graph.mode_edges(s_valid, K)

        m_embs = self.mode_tokens.weight.unsqueeze(0).expand(N * H, K, D)
        m_embs = self.t2m_attn_layer(m_embs, t2m, self.t2m_emb_layer(t2m_attr), x_src=t_embs) + self._lane_attention(
            self.l2m_attn_layer, m_embs, l2m, l2m_attr, l_src
        )
        m2m_a_embs, m2m_h_embs = self.m2m_a_emb_layer(m2m_a_attr), self.m2m_h_emb_layer(m2m_h_attr)
        for i in range(self.num_attn_layers):
            m_embs = self.m2m_a_attn_layers[i](m_embs, m2m_a, m2m_a_embs)
            m_embs = self.m2m_h_attn_layers[i](m_embs, m2m_h, m2m_h_embs)
            m_embs = self.m2m_s_attn_layers[i](m_embs.reshape(N * H * K, 1, D), m2m_s).reshape(N * H, K, D)

        local = self.traj_propose(m_embs).reshape(N, H, K, F, 2)
        traj_propose = traj_to_global(local, pos.unsqueeze(2), heading.unsqueeze(2))

        # ---- refinement stage: anchors differ per mode, edges on queries ----
        proposal = traj_propose.detach()
        n_pos = proposal[:, :, :, F // 2]  # (N, H, K, 2)
        _, n_heading = angle_and_length(proposal[:, :, :, F // 2] - proposal[:, :, :, F // 2 - 1])
        proposal = traj_to_local(proposal, n_pos, n_heading)
        n_embs = self.proposal_to_anchor(proposal.reshape(N * H * K, 1, F * 2))
        q_pos, q_heading = n_pos.reshape(-1, 2), n_heading.reshape(-1)
        q_valid = s_valid.repeat_interleave(K)

        t2n = graph.expand_modes(t2m, K, source_has_modes=False)
        t2n_attr = _with_interval(
            self._relative(s_pos[t2n[0]], s_heading[t2n[0]], q_pos[t2n[1]], q_heading[t2n[1]]),
            step_of[t2n[0]] - step_of[t2n[1] // K] - F // 2,
        )
        l2n = graph.lane_edges(lane_pos, lane_visible, lane_ptr, q_pos, q_valid, agent_ptr * H * K, self.l2a_radius)
        l2n_attr = self._relative(lane_pos[l2n[0]], lane_heading[l2n[0]], q_pos[l2n[1]], q_heading[l2n[1]])
        n2n_a = graph.within_radius(graph.expand_modes(edges.agent, K), q_pos, self.a2a_radius)
        n2n_h = graph.expand_modes(m2m_h, K)
        n2n_h_attr = _with_interval(
            self._relative(q_pos[n2n_h[0]], q_heading[n2n_h[0]], q_pos[n2n_h[1]], q_heading[n2n_h[1]]),
            step_of[n2n_h[0] // K] - step_of[n2n_h[1] // K],
        )

        def pair_attr(e: torch.Tensor) -> torch.Tensor:
            return self._relative(q_pos[e[0]], q_heading[e[0]], q_pos[e[1]], q_heading[e[1]])

        n_embs = self.t2n_attn_layer(n_embs, t2n, self.t2m_emb_layer(t2n_attr), x_src=t_embs) + self._lane_attention(
            self.l2n_attn_layer, n_embs, l2n, l2n_attr, l_src
        )
        n2n_a_embs = self.m2m_a_emb_layer(pair_attr(n2n_a))
        n2n_h_embs = self.m2m_h_emb_layer(n2n_h_attr)
        n2n_s_embs = self.m2m_s_emb_layer(pair_attr(m2m_s))
        for i in range(self.num_attn_layers):
            n_embs = self.n2n_a_attn_layers[i](n_embs, n2n_a, n2n_a_embs)
            n_embs = self.n2n_h_attn_layers[i](n_embs, n2n_h, n2n_h_embs)
            n_embs = self.n2n_s_attn_layers[i](n_embs, m2m_s, n2n_s_embs)

        refine = self.traj_refine(n_embs).reshape(N, H, K, F, 2)
        traj_refine = traj_to_global(proposal + refine, n_pos, n_heading)
        prob = self.prob_norm(self.prob_decoder(n_embs.detach()).reshape(N, H, K))
        return {
            "traj_propose": traj_propose,
            "traj_refine": traj_refine,
            "prob": prob,
            "refine_embs": n_embs.reshape(N, H, K, D),
            "query_position": pos,
            "query_heading": heading,
            "query_valid": valid,
        }
