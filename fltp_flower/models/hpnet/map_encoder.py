"""HPNet map encoder: centerline vectors -> lane segments (c2l), then lane-lane attention (l2l).

Mirrors the official `modules/map_encoder.py` (names and maths). Lane-lane edges: adjacent (hop 1) and,
for predecessor and successor relations, the pairs joined by a walk of exactly h edges for h = 1..num_hops
(non-zero pattern of A^h, as the official `generate_reachable_matrix`). 7-d edge attribute:
[distance, angle, relative heading, hop, one-hot(adjacent, predecessor, successor)].
"""

from __future__ import annotations

import torch
from torch import nn

from fltp_flower.models.hpnet.geometry import relative_features
from fltp_flower.models.hpnet.layers import GraphAttention, TwoLayerMLP

EDGE_TYPES = ("adjacent", "predecessor", "successor")


def reachable_edges(edge_index: torch.Tensor, num_hops: int, num_nodes: int) -> list[torch.Tensor]:
    """Edges of A, A², …, A^num_hops (binary patterns): list of (2, E_h) long, sorted row-major, no duplicates.

    edge_index: (2, E) long, row 0 = source, row 1 = destination; (a, c) is in hop h when a walk
    a -> … -> c of h edges exists (self-pairs included when the lane graph has a cycle).
    """
    def unique_pairs(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
        key = torch.unique(src * num_nodes + dst)
        return torch.stack([key // num_nodes, key % num_nodes])

    base = unique_pairs(edge_index[0], edge_index[1])
    out_degree = torch.bincount(base[0], minlength=num_nodes)
    first_out = torch.cumsum(out_degree, 0) - out_degree  # base is sorted by source
    current, hops = base, []
    for _ in range(num_hops):
        hops.append(current)
        # extend every walk a -> b by each edge b -> c
        count = out_degree[current[1]]
        walk = torch.repeat_interleave(torch.arange(current.shape[1], device=base.device), count)
        step = torch.arange(int(count.sum()), device=base.device) - (torch.cumsum(count, 0) - count)[walk]
        nxt = base[1][first_out[current[1]][walk] + step]
        current = unique_pairs(current[0][walk], nxt)
    return hops


class MapEncoder(nn.Module):
    """Lane-segment embeddings (L, D) from a collated HPNet batch (see `features.py` for the keys)."""

    def __init__(self, hidden_dim: int, num_hops: int, num_heads: int, dropout: float,
                 angle_cut_eps: float = 0.0) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.angle_cut_eps = angle_cut_eps
        self.num_hops = num_hops
        self.c_emb_layer = TwoLayerMLP(1, hidden_dim, hidden_dim)
        self.l_emb_layer = TwoLayerMLP(4, hidden_dim, hidden_dim)
        self.c2l_emb_layer = TwoLayerMLP(3, hidden_dim, hidden_dim)
        self.l2l_emb_layer = TwoLayerMLP(7, hidden_dim, hidden_dim)
        self.c2l_attn_layer = GraphAttention(hidden_dim, num_heads, dropout, True, False)
        self.l2l_attn_layer = GraphAttention(hidden_dim, num_heads, dropout, True, True)

    def _relative(self, src_pos: torch.Tensor, src_heading: torch.Tensor, dst_pos: torch.Tensor,
                  dst_heading: torch.Tensor) -> torch.Tensor:
        """`relative_features` with this model's branch cut (`angle_cut_eps`; 0 = official)."""
        return relative_features(src_pos, src_heading, dst_pos, dst_heading, cut_eps=self.angle_cut_eps)

    def lane_edges(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """All l2l edges: (edge_index (2, E), hop (E,) float, type one-hot (E, 3) float)."""
        num_lanes = batch["lane_position"].shape[0]
        parts = [(batch["lane_adjacent_edge_index"], 1, 0)]
        for type_idx, key in ((1, "lane_predecessor_edge_index"), (2, "lane_successor_edge_index")):
            for hop, edges in enumerate(reachable_edges(batch[key], self.num_hops, num_lanes), start=1):
                parts.append((edges, hop, type_idx))
        index = torch.cat([p[0] for p in parts], dim=1)
        dtype = batch["lane_position"].dtype
        hop = torch.cat([torch.full((p[0].shape[1],), float(p[1]), dtype=dtype) for p in parts])
        types = torch.cat([torch.full((p[0].shape[1],), p[2], dtype=torch.long) for p in parts])
        one_hot = nn.functional.one_hot(types, len(EDGE_TYPES)).to(dtype)
        return index.to(batch["lane_position"].device), hop.to(index.device), one_hot.to(index.device)

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        c_embs = self.c_emb_layer(batch["centerline_length"].unsqueeze(-1))  # (C, D)
        lane_input = torch.stack(
            [
                batch["lane_length"],
                batch["lane_is_intersection"].to(batch["lane_length"].dtype),
                batch["lane_turn_direction"].to(batch["lane_length"].dtype),
                batch["lane_traffic_control"].to(batch["lane_length"].dtype),
            ],
            dim=-1,
        )
        l_embs = self.l_emb_layer(lane_input)  # (L, D)
        lane_pos, lane_heading = batch["lane_position"], batch["lane_heading"]

        c2l = batch["centerline_to_lane_edge_index"]
        c2l_attr = self._relative(
            batch["centerline_position"][c2l[0]], batch["centerline_heading"][c2l[0]],
            lane_pos[c2l[1]], lane_heading[c2l[1]],
        )
        l2l, hop, one_hot = self.lane_edges(batch)
        l2l_attr = self._relative(lane_pos[l2l[0]], lane_heading[l2l[0]], lane_pos[l2l[1]], lane_heading[l2l[1]])
        l2l_attr = torch.cat([l2l_attr, hop.unsqueeze(-1), one_hot], dim=-1)

        l_embs = self.c2l_attn_layer(
            l_embs.unsqueeze(1), c2l, self.c2l_emb_layer(c2l_attr), x_src=c_embs.unsqueeze(1)
        )
        l_embs = self.l2l_attn_layer(l_embs, l2l, self.l2l_emb_layer(l2l_attr))
        return l_embs.squeeze(1)
