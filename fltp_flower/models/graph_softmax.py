"""Softmax over graph edges grouped by target node, shared by HiVT and HPNet (PyG `softmax` semantics)."""

from __future__ import annotations

import torch


def grouped_softmax(scores: torch.Tensor, index: torch.Tensor, num_groups: int) -> torch.Tensor:
    """Softmax of `scores` (E, ...) over the edges sharing the same `index` (E,) entry; the 1e-16 in the
    denominator is PyG's, so that a group's weights match the official models' bit for bit."""
    expand = index.view(-1, *([1] * (scores.dim() - 1))).expand_as(scores)
    group_max = scores.new_full((num_groups, *scores.shape[1:]), float("-inf"))
    group_max = group_max.scatter_reduce(0, expand, scores.detach(), reduce="amax", include_self=True)
    exp = (scores - group_max.index_select(0, index)).exp()
    denom = scores.new_zeros((num_groups, *scores.shape[1:])).index_add_(0, index, exp)
    return exp / (denom.index_select(0, index) + 1e-16)
