"""HiVT local encoder: agent-agent (AA) attention per step, temporal transformer, agent-lane (AL) attention.

Same modules and parameter names as the official `models/local_encoder.py`. Differences are in evaluation only:
the AA encoder processes all T historical steps as one batched graph (the official `parallel=True` path, which is
the same function as its per-step training loop), the temporal transformer uses fused scaled-dot-product attention
(causal mask = the official `generate_square_subsequent_mask`) and evaluates its last layer for the cls token only
(the only position the encoder returns).

Vectors are rotated into each target agent's frame as row vectors: v @ R_i with R_i = [[cos, −sin], [sin, cos]].
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fltp_flower.models.hivt.attention import GatedAttentionBlock, edge_layout
from fltp_flower.models.hivt.embedding import MultipleInputEmbedding, SingleInputEmbedding, init_weights
from fltp_flower.models.hivt.ops import Dropout, dropout

NUM_IS_INTERSECTION, NUM_TURN_DIRECTIONS, NUM_TRAFFIC_CONTROL = 2, 3, 2


def rotate_rows(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """v [..., 2] @ R with R = [[cos, −sin], [sin, cos]] given cos, sin of shape [...]."""
    vx, vy = v.unbind(-1)
    return torch.stack((vx * cos + vy * sin, vy * cos - vx * sin), dim=-1)


class AAEncoder(GatedAttentionBlock):
    """Agent-agent attention at every historical step; output [T, N, D]."""

    def __init__(
        self,
        historical_steps: int,
        node_dim: int,
        edge_dim: int,
        embed_dim: int,
        num_heads: int = 8,
        dropout: float = 0.1,
    ) -> None:
        super().__init__(embed_dim, num_heads, dropout)
        self.historical_steps = historical_steps
        self.center_embed = SingleInputEmbedding(node_dim, embed_dim)
        self.nbr_embed = MultipleInputEmbedding([node_dim, edge_dim], embed_dim)
        self._make_attention_layers()
        self.bos_token = nn.Parameter(torch.empty(historical_steps, embed_dim))
        nn.init.normal_(self.bos_token, mean=0.0, std=0.02)
        self.apply(init_weights)

    def forward(
        self,
        x: torch.Tensor,
        positions: torch.Tensor,
        valid: torch.Tensor,
        bos_mask: torch.Tensor,
        edge_index: torch.Tensor,
        cos: torch.Tensor,
        sin: torch.Tensor,
        radius: float,
    ) -> torch.Tensor:
        """Args: x [N, T, 2] displacements; positions [N, T, 2]; valid, bos_mask [N, T] bool; edge_index [2, E]
        (all candidate pairs j -> i); cos, sin [N] of the agents' rotate angles. Returns [T, N, D]."""
        num_nodes, steps = x.shape[0], self.historical_steps
        center = self.center_embed(rotate_rows(x.transpose(0, 1), cos, sin))  # [T, N, D]
        center = torch.where(bos_mask.t().unsqueeze(-1), self.bos_token.unsqueeze(-2), center)
        center = center.reshape(steps * num_nodes, -1)
        src, dst = edge_index
        with (
            torch.no_grad()
        ):  # edges of each step: both ends valid and closer than `radius` (DistanceDropEdge)
            valid_t = valid.t()
            rel_all = positions.index_select(0, src) - positions.index_select(0, dst)  # [E, T, 2]
            keep = (
                valid_t[:, src]
                & valid_t[:, dst]
                & (torch.norm(rel_all.transpose(0, 1), p=2, dim=-1) < radius)
            )
            step_idx, pair_idx = keep.nonzero(as_tuple=True)
            layout = edge_layout(step_idx * num_nodes + dst[pair_idx], steps * num_nodes)
            step_idx, pair_idx = step_idx[layout.order], pair_idx[layout.order]
        j, i = src[pair_idx], dst[pair_idx]
        cos_i, sin_i = cos[i], sin[i]
        nbr = self.nbr_embed(
            [
                rotate_rows(x[j, step_idx], cos_i, sin_i),
                rotate_rows(rel_all[pair_idx, step_idx], cos_i, sin_i),
            ],
            out_rows=(layout.rows, layout.num_rows),
        )
        center = center + self.attend(self.norm1(center), nbr, layout, padded=True)
        center = self.feed_forward(center)
        return center.view(steps, num_nodes, -1)


class TemporalEncoderLayer(nn.Module):
    """Pre-norm transformer layer (official names: self_attn, linear1/2, norm1/2, dropout, dropout1/2)."""

    def __init__(self, embed_dim: int, num_heads: int = 8, dropout: float = 0.1) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(embed_dim=embed_dim, num_heads=num_heads, dropout=dropout)
        self.linear1 = nn.Linear(embed_dim, embed_dim * 4)
        self.dropout = Dropout(dropout)
        self.linear2 = nn.Linear(embed_dim * 4, embed_dim)
        self.norm1 = nn.LayerNorm(embed_dim)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.dropout1 = Dropout(dropout)
        self.dropout2 = Dropout(dropout)

    def forward(self, x: torch.Tensor, last_only: bool = False) -> torch.Tensor:
        """x [N, S, D] batch-first, causal self-attention. last_only: return [N, 1, D] for the last position only."""
        n, s, d = x.shape
        attn = self.self_attn
        heads = attn.num_heads
        qkv = F.linear(self.norm1(x), attn.in_proj_weight, attn.in_proj_bias).view(n, s, 3, heads, d // heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # [N, H, S, Dh]
        if last_only:  # the cls token (last position) sees every step
            q, x = q[:, :, -1:], x[:, -1:]
        if self.training and attn.dropout > 0.0:  # explicit softmax so the weights use the fast dropout
            scores = torch.matmul(q, k.transpose(-1, -2)) * (d // heads) ** -0.5
            if not last_only:
                scores = scores.masked_fill(
                    torch.ones(s, s, dtype=torch.bool, device=x.device).triu(1), float("-inf")
                )
            out = torch.matmul(dropout(torch.softmax(scores, dim=-1), attn.dropout, True), v)
        else:
            out = F.scaled_dot_product_attention(q, k, v, is_causal=not last_only)
        out = out.transpose(1, 2).reshape(n, -1, d)
        x = x + self.dropout1(F.linear(out, attn.out_proj.weight, attn.out_proj.bias))
        return x + self.dropout2(self.linear2(self.dropout(F.relu(self.linear1(self.norm2(x))))))


class TransformerStack(nn.Module):
    """Layers + final LayerNorm, named like `nn.TransformerEncoder` (layers.{i}, norm)."""

    def __init__(self, embed_dim: int, num_heads: int, dropout: float, num_layers: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            [TemporalEncoderLayer(embed_dim, num_heads, dropout) for _ in range(num_layers)]
        )
        self.norm = nn.LayerNorm(embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, S, D] -> [N, D], the normalised output at the last position."""
        for layer in self.layers[:-1]:
            x = layer(x)
        return self.norm(self.layers[-1](x, last_only=True)).squeeze(1)


class TemporalEncoder(nn.Module):
    """[T, N, D] per-step embeddings + padding mask [N, T] -> [N, D] (cls token output)."""

    def __init__(
        self,
        historical_steps: int,
        embed_dim: int,
        num_heads: int = 8,
        num_layers: int = 4,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        self.transformer_encoder = TransformerStack(embed_dim, num_heads, dropout, num_layers)
        self.padding_token = nn.Parameter(torch.empty(historical_steps, 1, embed_dim))
        self.cls_token = nn.Parameter(torch.empty(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.empty(historical_steps + 1, 1, embed_dim))
        for token in (self.padding_token, self.cls_token, self.pos_embed):
            nn.init.normal_(token, mean=0.0, std=0.02)
        self.apply(init_weights)

    def forward(self, x: torch.Tensor, padding_mask: torch.Tensor) -> torch.Tensor:
        x = torch.where(padding_mask.t().unsqueeze(-1), self.padding_token, x)
        x = torch.cat((x, self.cls_token.expand(-1, x.shape[1], -1)), dim=0) + self.pos_embed  # [T+1, N, D]
        return self.transformer_encoder(x.transpose(0, 1).contiguous())


class ALEncoder(GatedAttentionBlock):
    """Agent-lane attention: lane vectors -> agents; output [N, D]."""

    def __init__(
        self, node_dim: int, edge_dim: int, embed_dim: int, num_heads: int = 8, dropout: float = 0.1
    ) -> None:
        super().__init__(embed_dim, num_heads, dropout)
        self.lane_embed = MultipleInputEmbedding([node_dim, edge_dim], embed_dim)
        self._make_attention_layers()
        self.is_intersection_embed = nn.Parameter(torch.empty(NUM_IS_INTERSECTION, embed_dim))
        self.turn_direction_embed = nn.Parameter(torch.empty(NUM_TURN_DIRECTIONS, embed_dim))
        self.traffic_control_embed = nn.Parameter(torch.empty(NUM_TRAFFIC_CONTROL, embed_dim))
        for table in (self.is_intersection_embed, self.turn_direction_embed, self.traffic_control_embed):
            nn.init.normal_(table, mean=0.0, std=0.02)
        self.apply(init_weights)

    def category_table(self) -> torch.Tensor:
        """[2·3·2, D] summed embeddings; row = is_intersection·6 + turn_direction·2 + traffic_control."""
        table = (
            self.is_intersection_embed[:, None, None]
            + self.turn_direction_embed[None, :, None]
            + self.traffic_control_embed[None, None, :]
        )
        return table.reshape(-1, self.embed_dim)

    def forward(
        self,
        x_actor: torch.Tensor,
        lane_vectors: torch.Tensor,
        lane_actor_index: torch.Tensor,
        lane_actor_vectors: torch.Tensor,
        is_intersections: torch.Tensor,
        turn_directions: torch.Tensor,
        traffic_controls: torch.Tensor,
        cos: torch.Tensor,
        sin: torch.Tensor,
        radius: float,
    ) -> torch.Tensor:
        """Args: x_actor [N, D]; lane_vectors [L, 2]; lane_actor_index [2, E] (lane row, agent row);
        lane_actor_vectors [E, 2]; the three categorical codes [L]; cos, sin [N]. Returns [N, D]."""
        codes = self._lane_codes(is_intersections, turn_directions, traffic_controls)
        with torch.no_grad():
            kept = torch.nonzero(torch.norm(lane_actor_vectors, p=2, dim=-1) < radius).squeeze(-1)
            layout = edge_layout(lane_actor_index[1][kept], x_actor.shape[0])
            kept = kept[layout.order]
        lane, agent = lane_actor_index[0][kept], lane_actor_index[1][kept]
        cos_i, sin_i = cos[agent], sin[agent]
        messages = self.lane_embed(
            [
                rotate_rows(lane_vectors[lane], cos_i, sin_i),
                rotate_rows(lane_actor_vectors[kept], cos_i, sin_i),
            ],
            codes[lane],
            self.category_table(),
            out_rows=(layout.rows, layout.num_rows),
        )
        x_actor = x_actor + self.attend(self.norm1(x_actor), messages, layout, padded=True)
        return self.feed_forward(x_actor)

    @staticmethod
    def _lane_codes(
        is_intersections: torch.Tensor, turn_directions: torch.Tensor, traffic_controls: torch.Tensor
    ) -> torch.Tensor:
        a, b, c = is_intersections.long(), turn_directions.long(), traffic_controls.long()
        if a.numel() and (
            int(a.max()) >= NUM_IS_INTERSECTION
            or int(b.max()) >= NUM_TURN_DIRECTIONS
            or int(c.max()) >= NUM_TRAFFIC_CONTROL
            or int(torch.stack((a, b, c)).min()) < 0
        ):
            raise ValueError(
                "lane categorical codes out of range (is_intersection<2, turn_direction<3, traffic_control<2)"
            )
        return (a * NUM_TURN_DIRECTIONS + b) * NUM_TRAFFIC_CONTROL + c


class LocalEncoder(nn.Module):
    """AA encoder -> temporal encoder -> AL encoder: local embedding [N, D] of every agent."""

    def __init__(
        self,
        historical_steps: int,
        node_dim: int,
        edge_dim: int,
        embed_dim: int,
        num_heads: int = 8,
        dropout: float = 0.1,
        num_temporal_layers: int = 4,
        local_radius: float = 50.0,
    ) -> None:
        super().__init__()
        self.historical_steps = historical_steps
        self.local_radius = float(local_radius)
        self.aa_encoder = AAEncoder(historical_steps, node_dim, edge_dim, embed_dim, num_heads, dropout)
        self.temporal_encoder = TemporalEncoder(
            historical_steps, embed_dim, num_heads, num_temporal_layers, dropout
        )
        self.al_encoder = ALEncoder(node_dim, edge_dim, embed_dim, num_heads, dropout)

    def forward(self, batch: dict, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        steps = self.historical_steps
        padding = batch["padding_mask"][:, :steps]
        out = self.aa_encoder(
            batch["x"],
            batch["positions"][:, :steps],
            ~padding,
            batch["bos_mask"],
            batch["edge_index"],
            cos,
            sin,
            self.local_radius,
        )
        out = self.temporal_encoder(out, padding)
        return self.al_encoder(
            out,
            batch["lane_vectors"],
            batch["lane_actor_index"],
            batch["lane_actor_vectors"],
            batch["is_intersections"],
            batch["turn_directions"],
            batch["traffic_controls"],
            cos,
            sin,
            self.local_radius,
        )
