"""Graph multi-head attention with HiVT's gated update, in plain torch (no torch-geometric).

Messages flow along edges j -> i (`index` = target i of each edge). For target i with normalised embedding x_i:
    q_i = W_q x_i,  k_e = W_k z_e,  v_e = W_v z_e                      (z_e: the edge's message embedding)
    α_e = softmax over the edges into i of (q_i · k_e) / sqrt(D/H), per head;  agg_i = Σ_e drop(α_e) v_e
    g_i = sigmoid(W_ih agg_i + W_hh x_i);  out_i = agg_i + g_i ⊙ (W_self x_i − agg_i)
followed by out_proj and dropout (the official `propagate` + `update` + `_mha_block`).
A target with no incoming edge gets agg = 0, as with PyG's `add` aggregation.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import torch
import torch.nn.functional as F
from torch import nn

from fltp_flower.models.graph_softmax import grouped_softmax
from fltp_flower.models.hivt.ops import Dropout, dropout


def graph_attention(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    index: torch.Tensor,
    num_heads: int,
    drop_p: float,
    training: bool,
) -> torch.Tensor:
    """Aggregate edge values into targets.

    Args:
        query: [N_t, D] per target node; key, value: [E, D] per edge; index: [E] int64 target of each edge.
    Returns:
        [N_t, D] Σ_e α_e v_e per head.
    """
    num_targets, dim = query.shape
    num_edges = key.shape[0]
    head_dim = dim // num_heads
    q = query.index_select(0, index).view(num_edges, num_heads, head_dim)
    scores = torch.einsum("ehd,ehd->eh", q, key.view(num_edges, num_heads, head_dim)) * head_dim**-0.5
    alpha = dropout(grouped_softmax(scores, index, num_targets), drop_p, training)
    messages = (value.view(num_edges, num_heads, head_dim) * alpha.unsqueeze(-1)).view(num_edges, dim)
    return query.new_zeros((num_targets, dim)).index_add_(0, index, messages)


@dataclass(frozen=True)
class EdgeLayout:
    """Edges grouped by target and padded per bucket of targets with similar in-degree.

    Targets with >= 1 incoming edge are sorted by in-degree and cut into buckets; bucket g holds n_g targets, each
    with M_g slots (M_g = the largest in-degree in the bucket), stored as rows [row_start_g, row_start_g + n_g·M_g)
    of one padded [rows, D] buffer. Edge inputs must be permuted by `order` before their messages are computed.

    Attributes:
        order: [E] edge permutation (sorted by target rank). rows: [E] padded row of each permuted edge.
        bucket_edges: number of (permuted, hence contiguous) edges of each bucket.
        targets: [N'] target ids in rank order. degrees: [N'] their in-degrees.
        buckets: (first rank, n_g, M_g, row_start) per bucket. num_rows: padded rows. num_targets: N_t.
    """

    order: torch.Tensor
    rows: torch.Tensor
    targets: torch.Tensor
    degrees: torch.Tensor
    buckets: tuple[tuple[int, int, int, int], ...]
    bucket_edges: tuple[int, ...]
    num_rows: int
    num_targets: int


@torch.no_grad()
def edge_layout(index: torch.Tensor, num_targets: int, max_buckets: int = 16) -> EdgeLayout:
    """The padded layout of edges with targets `index` [E] (values in [0, num_targets))."""
    degree = torch.bincount(index, minlength=num_targets)
    by_degree = torch.argsort(degree, stable=True)
    targets = by_degree[degree[by_degree] > 0]
    degrees = degree[targets]
    num_active = int(targets.numel())
    rank = torch.full((num_targets,), -1, dtype=torch.int64, device=index.device)
    rank[targets] = torch.arange(num_active, device=index.device)
    edge_rank = rank[index]
    order = torch.argsort(edge_rank, stable=True)
    sorted_rank = edge_rank[order]
    first_edge = torch.cumsum(degrees, 0) - degrees
    slot = torch.arange(index.numel(), device=index.device) - first_edge[sorted_rank]
    buckets, bucket_edges = [], []
    row_base = torch.zeros(num_active, dtype=torch.int64, device=index.device)
    row_start = 0
    bounds = torch.linspace(0, num_active, min(max_buckets, num_active) + 1).round().long().tolist()
    for lo, hi in pairwise(bounds):
        if hi <= lo:
            continue
        width = int(degrees[hi - 1])
        buckets.append((lo, hi - lo, width, row_start))
        bucket_edges.append(int(degrees[lo:hi].sum()))
        row_base[lo:hi] = row_start + torch.arange(hi - lo, device=index.device) * width
        row_start += (hi - lo) * width
    rows = row_base[sorted_rank] + slot
    return EdgeLayout(
        order, rows, targets, degrees, tuple(buckets), tuple(bucket_edges), row_start, num_targets
    )


def pad_edges(values: torch.Tensor, layout: EdgeLayout) -> torch.Tensor:
    """Edge rows [E, ...] in `layout.order` -> their padded rows [layout.num_rows, ...] (empty slots zero)."""
    padded = values.new_zeros((layout.num_rows, *values.shape[1:]))
    return padded.index_copy(0, layout.rows, values)


def padded_attention(
    query: torch.Tensor,
    messages: torch.Tensor,
    layout: EdgeLayout,
    lin_k: nn.Linear,
    lin_v: nn.Linear,
    num_heads: int,
    drop_p: float,
    training: bool,
    padded: bool = False,
) -> torch.Tensor:
    """`graph_attention(query, lin_k(messages), lin_v(messages), ...)` without projecting every edge.

    score_e,h = q_h · (W_k,h z_e + b_k,h) = z_e · (W_k,hᵀ q_h) + const(target, head); the constant cancels in the
    softmax. agg_h = Σ_e α_e,h (W_v,h z_e + b_v,h) = W_v,h (Σ_e α_e,h z_e) + b_v,h Σ_e α_e,h. Per bucket these are
    two thin batched matmuls over the padded messages.

    Args: query [N_t, D] (lin_q of the normalised targets); messages [E, D] in `layout.order`, or with
    padded=True already in the padded rows [layout.num_rows, D] (empty slots any finite value). Returns [N_t, D].
    """
    dim = query.shape[1]
    head_dim = dim // num_heads
    if not layout.buckets:  # no edges: every target aggregates nothing
        return query.new_zeros(query.shape) + 0.0 * (lin_k.bias.sum() + lin_v.bias.sum() + messages.sum())
    q = query.index_select(0, layout.targets).view(-1, num_heads, head_dim)
    q_key = torch.einsum("nhc,hcd->nhd", q, lin_k.weight.view(num_heads, head_dim, dim)) * head_dim**-0.5
    pooled, weight_sums = [], []
    if not padded:
        messages = pad_edges(messages, layout)
    # split (not slicing) so that the backward pass is one concatenation, not a zero-filled copy per bucket
    for (lo, count, width, _), z, q_bucket in zip(
        layout.buckets,
        messages.split([n * m for _, n, m, _ in layout.buckets]),
        q_key.split([n for _, n, _, _ in layout.buckets]),
    ):
        z = z.view(count, width, dim)
        scores = torch.bmm(z, q_bucket.transpose(1, 2))  # [n, M, H]
        empty = torch.arange(width, device=z.device) >= layout.degrees[lo : lo + count, None]
        alpha = dropout(
            torch.softmax(scores.masked_fill(empty.unsqueeze(-1), float("-inf")), dim=1), drop_p, training
        )
        pooled.append(torch.bmm(alpha.transpose(1, 2), z))  # [n, H, D]
        weight_sums.append(alpha.sum(1))  # [n, H]
    pooled_all, sums = torch.cat(pooled), torch.cat(weight_sums)
    values = torch.einsum("nhd,hcd->nhc", pooled_all, lin_v.weight.view(num_heads, head_dim, dim))
    values = values + sums.unsqueeze(-1) * lin_v.bias.view(num_heads, head_dim)
    agg = query.new_zeros(query.shape).index_put((layout.targets,), values.reshape(-1, dim))
    return agg + 0.0 * lin_k.bias.sum()  # b_k provably has zero gradient; keep it in the graph


class GatedAttentionBlock(nn.Module):
    """Pre-norm block: x + Drop(OutProj(GatedMHA(LN1(x), edges))), then x + MLP(LN2(x)).

    Parameter names follow the official AAEncoder / ALEncoder (lin_q, lin_k, lin_v, lin_self, lin_ih, lin_hh,
    out_proj, norm1, norm2, mlp); subclasses add their message embeddings.
    """

    def __init__(self, embed_dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.dropout = dropout

    def _make_attention_layers(self) -> None:
        d, p = self.embed_dim, self.dropout
        self.lin_q = nn.Linear(d, d)
        self.lin_k = nn.Linear(d, d)
        self.lin_v = nn.Linear(d, d)
        self.lin_self = nn.Linear(d, d)
        self.attn_drop = Dropout(p)
        self.lin_ih = nn.Linear(d, d)
        self.lin_hh = nn.Linear(d, d)
        self.out_proj = nn.Linear(d, d)
        self.proj_drop = Dropout(p)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(
            nn.Linear(d, d * 4), nn.ReLU(inplace=True), Dropout(p), nn.Linear(d * 4, d), Dropout(p)
        )

    def attend(
        self, x_norm: torch.Tensor, messages: torch.Tensor, layout: EdgeLayout, padded: bool = False
    ) -> torch.Tensor:
        """Gated MHA update of targets x_norm [N_t, D] from edge messages [E, D] (in `layout.order`; padded=True:
        [layout.num_rows, D] in the padded rows) -> [N_t, D] (after out_proj)."""
        d = self.embed_dim
        node = F.linear(
            x_norm,
            torch.cat((self.lin_q.weight, self.lin_hh.weight, self.lin_self.weight)),
            torch.cat((self.lin_q.bias, self.lin_hh.bias, self.lin_self.bias)),
        )
        query, hidden, self_proj = node.split(d, dim=-1)
        agg = padded_attention(
            query,
            messages,
            layout,
            self.lin_k,
            self.lin_v,
            self.num_heads,
            self.attn_drop.p,
            self.training,
            padded,
        )
        gate = torch.sigmoid(self.lin_ih(agg) + hidden)
        updated = agg + gate * (self_proj - agg)
        return self.proj_drop(self.out_proj(updated))

    def feed_forward(self, x: torch.Tensor) -> torch.Tensor:
        """x + MLP(LN2(x))."""
        return x + self.mlp(self.norm2(x))
