"""HiVT global interactor (official `models/global_interactor.py` modules and names, plain-torch message passing).

Edges: all ordered pairs j -> i of agents valid at the last historical step (no distance cut);
rel_pos = (p_j − p_i) @ R_i, rel_theta = θ_j − θ_i, edge embedding e_ij = rel_embed([rel_pos, (cos, sin) rel_theta]).
Each layer: q = W_q x_i, k = W_kn x_j + W_ke e_ij, v = W_vn x_j + W_ve e_ij, gated update, FFN.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fltp_flower.models.hivt.attention import graph_attention
from fltp_flower.models.hivt.embedding import MultipleInputEmbedding, init_weights
from fltp_flower.models.hivt.local_encoder import rotate_rows
from fltp_flower.models.hivt.ops import Dropout


class GlobalInteractorLayer(nn.Module):
    """x [N, D] + edge embeddings [E, D] -> [N, D]."""

    def __init__(self, embed_dim: int, num_heads: int = 8, dropout: float = 0.1) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        d = embed_dim
        self.lin_q_node = nn.Linear(d, d)
        self.lin_k_node = nn.Linear(d, d)
        self.lin_k_edge = nn.Linear(d, d)
        self.lin_v_node = nn.Linear(d, d)
        self.lin_v_edge = nn.Linear(d, d)
        self.lin_self = nn.Linear(d, d)
        self.attn_drop = Dropout(dropout)
        self.lin_ih = nn.Linear(d, d)
        self.lin_hh = nn.Linear(d, d)
        self.out_proj = nn.Linear(d, d)
        self.proj_drop = Dropout(dropout)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(
            nn.Linear(d, d * 4),
            nn.ReLU(inplace=True),
            Dropout(dropout),
            nn.Linear(d * 4, d),
            Dropout(dropout),
        )

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor, edge_embed: torch.Tensor) -> torch.Tensor:
        d = self.embed_dim
        src, dst = edge_index
        h = self.norm1(x)
        node = F.linear(
            h,
            torch.cat(
                (
                    self.lin_q_node.weight,
                    self.lin_k_node.weight,
                    self.lin_v_node.weight,
                    self.lin_hh.weight,
                    self.lin_self.weight,
                )
            ),
            torch.cat(
                (
                    self.lin_q_node.bias,
                    self.lin_k_node.bias,
                    self.lin_v_node.bias,
                    self.lin_hh.bias,
                    self.lin_self.bias,
                )
            ),
        )
        query, key_node, value_node, hidden, self_proj = node.split(d, dim=-1)
        edge = F.linear(
            edge_embed,
            torch.cat((self.lin_k_edge.weight, self.lin_v_edge.weight)),
            torch.cat((self.lin_k_edge.bias, self.lin_v_edge.bias)),
        )
        key_edge, value_edge = edge.split(d, dim=-1)
        key = key_node.index_select(0, src) + key_edge
        value = value_node.index_select(0, src) + value_edge
        agg = graph_attention(query, key, value, dst, self.num_heads, self.attn_drop.p, self.training)
        gate = torch.sigmoid(self.lin_ih(agg) + hidden)
        x = x + self.proj_drop(self.out_proj(agg + gate * (self_proj - agg)))
        return x + self.mlp(self.norm2(x))


class GlobalInteractor(nn.Module):
    """Local embeddings [N, D] -> per-mode global embeddings [F, N, D]."""

    def __init__(
        self,
        historical_steps: int,
        embed_dim: int,
        edge_dim: int,
        num_modes: int = 6,
        num_heads: int = 8,
        num_layers: int = 3,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        self.historical_steps = historical_steps
        self.embed_dim = embed_dim
        self.num_modes = num_modes
        self.rel_embed = MultipleInputEmbedding([edge_dim, edge_dim], embed_dim)
        self.global_interactor_layers = nn.ModuleList(
            [GlobalInteractorLayer(embed_dim, num_heads, dropout) for _ in range(num_layers)]
        )
        self.norm = nn.LayerNorm(embed_dim)
        self.multihead_proj = nn.Linear(embed_dim, num_modes * embed_dim)
        self.apply(init_weights)

    def forward(
        self, batch: dict, local_embed: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
    ) -> torch.Tensor:
        last = self.historical_steps - 1
        src, dst = batch["edge_index"]
        valid = ~batch["padding_mask"][:, last]
        keep = valid[src] & valid[dst]
        src, dst = src[keep], dst[keep]
        pos = batch["positions"][:, last]
        rel_pos = rotate_rows(pos[src] - pos[dst], cos[dst], sin[dst])
        angles = batch["rotate_angles"]
        rel_theta = angles[src] - angles[dst]
        edge_embed = self.rel_embed(
            [rel_pos, torch.stack((torch.cos(rel_theta), torch.sin(rel_theta)), dim=-1)]
        )
        x = local_embed
        edge_index = torch.stack((src, dst))
        for layer in self.global_interactor_layers:
            x = layer(x, edge_index, edge_embed)
        x = self.multihead_proj(self.norm(x)).view(-1, self.num_modes, self.embed_dim)  # [N, F, D]
        return x.transpose(0, 1)  # [F, N, D]
