"""HPNet building blocks in plain torch: TwoLayerMLP, GraphAttention, weight init, grouped softmax.

Parameter names mirror the official `layers/` (XiaolongTang23/HPNet), so an official state dict maps
key-for-key. The attention is written for "mode-shared" graphs: nodes carry a mode axis
(`x_dst` [N_dst, K, D]) while the edge list and edge attributes live on the base nodes (one edge
serves all K modes). With K = 1 this is the ordinary sparse graph attention of the official code.
"""

from __future__ import annotations

import torch
from torch import nn

from fltp_flower.models.graph_softmax import grouped_softmax


def init_weights(module: nn.Module, generator: torch.Generator | None = None) -> None:
    """The official init: xavier-uniform Linear (zero bias), N(0, 0.02) Embedding, unit LayerNorm."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight, generator=generator)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, mean=0.0, std=0.02, generator=generator)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


class TwoLayerMLP(nn.Module):
    """Linear(in, hidden) - LayerNorm - ReLU - Linear(hidden, out); (..., in) -> (..., out)."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(input_dim, hidden_dim),
            nn.LayerNorm(hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, output_dim),
        )

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        return self.mlp(input)


class GraphAttention(nn.Module):
    """Pre-norm multi-head graph attention + FFN, as the official `GraphAttention` (no gate, no out-proj).

    out = LN_dst(x_dst) + Σ_j softmax_j(q_i·(k_j + ek_ij)/√d) (v_j + ev_ij);  out += FFN(LN_ffn(out)).
    """

    def __init__(
        self, hidden_dim: int, num_heads: int, dropout: float, has_edge_attr: bool, if_self_attention: bool
    ) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = hidden_dim // num_heads
        self.has_edge_attr = has_edge_attr
        self.if_self_attention = if_self_attention
        self.q = nn.Linear(hidden_dim, hidden_dim)
        self.k = nn.Linear(hidden_dim, hidden_dim)
        self.v = nn.Linear(hidden_dim, hidden_dim)
        if has_edge_attr:
            self.edge_k = nn.Linear(hidden_dim, hidden_dim)
            self.edge_v = nn.Linear(hidden_dim, hidden_dim)
        self.ffn = nn.Sequential(
            nn.Linear(hidden_dim, hidden_dim * 4),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(hidden_dim * 4, hidden_dim),
        )
        self.attn_drop = nn.Dropout(dropout)
        self.mha_prenorm_src = nn.LayerNorm(hidden_dim)
        if not if_self_attention:
            self.mha_prenorm_dst = nn.LayerNorm(hidden_dim)
        if has_edge_attr:
            self.mha_prenorm_edge = nn.LayerNorm(hidden_dim)
        self.ffn_prenorm = nn.LayerNorm(hidden_dim)

    def forward(
        self,
        x_dst: torch.Tensor,
        edge_index: torch.Tensor,
        edge_attr: torch.Tensor | None = None,
        x_src: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Attend from sources to destinations.

        x_dst: (N_dst, K, D) destination nodes (K modes share each base node's edges).
        x_src: (N_src, K_src, D) with K_src in {1, K}; None for self-attention (x_src = x_dst).
        edge_index: (2, E) long, row 0 = source base node, row 1 = destination base node.
        edge_attr: (E, D) edge embeddings (shared by the K modes), or None.
        Returns (N_dst, K, D).
        """
        if self.if_self_attention:
            x_dst = x_src = self.mha_prenorm_src(x_dst)
        else:
            assert x_src is not None
            x_src = self.mha_prenorm_src(x_src)
            x_dst = self.mha_prenorm_dst(x_dst)
        x_dst = x_dst + self._attend(x_src, x_dst, edge_index, edge_attr)
        return x_dst + self.ffn(self.ffn_prenorm(x_dst))

    def _attend(
        self, x_src: torch.Tensor, x_dst: torch.Tensor, edge_index: torch.Tensor, edge_attr: torch.Tensor | None
    ) -> torch.Tensor:
        num_dst, num_modes, dim = x_dst.shape
        src, dst = edge_index[0], edge_index[1]
        heads, head_dim = self.num_heads, self.head_dim
        # Linear maps commute with gathering: project nodes once, then gather per edge.
        query = self.q(x_dst).index_select(0, dst)  # (E, K, D)
        key = self.k(x_src).index_select(0, src)  # (E, K_src, D)
        value = self.v(x_src).index_select(0, src)
        if self.has_edge_attr:
            assert edge_attr is not None
            edge_attr = self.mha_prenorm_edge(edge_attr)
            key = key + self.edge_k(edge_attr).unsqueeze(1)
            value = value + self.edge_v(edge_attr).unsqueeze(1)
        num_edges = src.shape[0]
        query = query.view(num_edges, num_modes, heads, head_dim)
        key = key.view(num_edges, -1, heads, head_dim)
        value = value.view(num_edges, -1, heads, head_dim)
        scores = (query * key).sum(-1) / head_dim**0.5  # (E, K, heads)
        weight = self.attn_drop(grouped_softmax(scores, dst, num_dst))
        message = (value * weight.unsqueeze(-1)).reshape(num_edges, num_modes, dim)
        return x_dst.new_zeros(num_dst, num_modes, dim).index_add_(0, dst, message)
