"""HiVT input embeddings (same modules, parameter names and initialisation as the official `models/embedding.py`).

`SingleInputEmbedding(c, D)`: Linear(c,D)-LN-ReLU-Linear(D,D)-LN-ReLU-Linear(D,D)-LN.
`MultipleInputEmbedding([c1, c2, ...], D)`: per input Linear(c_k,D)-LN-ReLU-Linear(D,D), summed (+ categorical
embeddings), then LN-ReLU-Linear(D,D)-LN.

Both have a fast path that is the same function, evaluated with fewer passes over the big [E, D] tensors:
* Linear(c,D) followed by LayerNorm of a low-dimensional input u ∈ R^c has a closed form: with W_c, b_c the weight
  and bias centred over the D outputs, var(u) = |W_c u + b_c|² / D is a quadratic in u (computed per row from c
  numbers), so LN(W u + b) = [u·rstd, rstd] @ [γ⊙W_c, γ⊙b_c]ᵀ + β — one small-K GEMM instead of Linear + LN.
* The per-branch first (closed-form) layers are one GEMM with a block-diagonal weight, the second Linears one GEMM
  over [h_1, h_2]; their biases and the categorical embeddings are one [C, D] table whose row per edge is added
  after it (a gather, no [E, D] embedding per category).
* `MultipleInputEmbedding` runs everything after the closed-form features in cache-sized row chunks with a
  recomputing backward (`edge_mlp.py`), so no [E, k·D] hidden activation is ever stored.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fltp_flower.models.hivt.edge_mlp import edge_mlp


def init_weights(module: nn.Module) -> None:
    """The official HiVT initialisation: xavier-uniform Linear weights, zero biases, unit LayerNorms."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.MultiheadAttention):
        bound = (6.0 / (2 * module.embed_dim)) ** 0.5
        nn.init.uniform_(module.in_proj_weight, -bound, bound)
        nn.init.zeros_(module.in_proj_bias)
        nn.init.xavier_uniform_(module.out_proj.weight)
        nn.init.zeros_(module.out_proj.bias)


class _SmallInputLinear(torch.autograd.Function):
    """features [E, k] @ weight[n, k].T for small k, with a weight gradient computed as features.T @ grad
    (MKL is ~10x slower on the grad.T @ features orientation autograd would pick for k < 8)."""

    @staticmethod
    def forward(ctx, features: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(features, weight)
        return features @ weight.t()

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        features, weight = ctx.saved_tensors
        grad_features = grad @ weight if ctx.needs_input_grad[0] else None
        grad_weight = (features.t() @ grad).t() if ctx.needs_input_grad[1] else None
        return grad_features, grad_weight


def small_input_linear(features: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """features [E, k] -> [E, n] = features @ weight.T (weight [n, k])."""
    return _SmallInputLinear.apply(features, weight)


def linear_layernorm_features(
    u: torch.Tensor, linear: nn.Linear, norm: nn.LayerNorm
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Closed form of `norm(linear(u))` for a low-dimensional u [E, c].

    Returns (features [E, c+1], weight [D, c+1], bias [D]) with norm(linear(u)) == features @ weight.T + bias.
    """
    w, b = linear.weight, linear.bias  # [D, c], [D]
    dim = w.shape[0]
    w_c = w - w.mean(dim=0, keepdim=True)
    b_c = b - b.mean()
    # var(u) = uᵀ A u + 2 pᵀ u + r  (float64: the quadratic form is cheap and must not cancel badly)
    a = (w_c.t() @ w_c).double() / dim
    p = (w_c.t() @ b_c).double() / dim
    r = (b_c @ b_c).double() / dim
    u64 = u.double()
    var = ((u64 @ a) * u64).sum(-1) + 2.0 * (u64 @ p) + r
    rstd = torch.rsqrt(var + norm.eps).to(u.dtype).unsqueeze(-1)  # [E, 1]
    features = torch.cat((u * rstd, rstd), dim=-1)
    weight = torch.cat((norm.weight.unsqueeze(-1) * w_c, (norm.weight * b_c).unsqueeze(-1)), dim=-1)
    return features, weight, norm.bias


class SingleInputEmbedding(nn.Module):
    """[*, c] -> [*, D]."""

    def __init__(self, in_channel: int, out_channel: int) -> None:
        super().__init__()
        self.embed = nn.Sequential(
            nn.Linear(in_channel, out_channel),
            nn.LayerNorm(out_channel),
            nn.ReLU(inplace=True),
            nn.Linear(out_channel, out_channel),
            nn.LayerNorm(out_channel),
            nn.ReLU(inplace=True),
            nn.Linear(out_channel, out_channel),
            nn.LayerNorm(out_channel),
        )
        self.apply(init_weights)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        e = self.embed
        features, weight, bias = linear_layernorm_features(x.reshape(-1, x.shape[-1]), e[0], e[1])
        ones = torch.ones((features.shape[0], 1), dtype=features.dtype, device=features.device)
        h = small_input_linear(
            torch.cat((features, ones), -1), torch.cat((weight, bias.unsqueeze(-1)), -1)
        ).relu_()
        h = F.layer_norm(
            F.linear(h, e[3].weight, e[3].bias), e[4].normalized_shape, e[4].weight, e[4].bias, e[4].eps
        )
        h = F.layer_norm(
            F.linear(h.relu_(), e[6].weight, e[6].bias),
            e[7].normalized_shape,
            e[7].weight,
            e[7].bias,
            e[7].eps,
        )
        return h.view(*lead, -1)


class MultipleInputEmbedding(nn.Module):
    """Continuous inputs [E, c_k] (+ categorical embeddings [E, D]) -> [E, D]."""

    def __init__(self, in_channels: list[int], out_channel: int) -> None:
        super().__init__()
        self.module_list = nn.ModuleList(
            [
                nn.Sequential(
                    nn.Linear(in_channel, out_channel),
                    nn.LayerNorm(out_channel),
                    nn.ReLU(inplace=True),
                    nn.Linear(out_channel, out_channel),
                )
                for in_channel in in_channels
            ]
        )
        self.aggr_embed = nn.Sequential(
            nn.LayerNorm(out_channel),
            nn.ReLU(inplace=True),
            nn.Linear(out_channel, out_channel),
            nn.LayerNorm(out_channel),
        )
        self.apply(init_weights)

    def forward(
        self,
        continuous_inputs: list[torch.Tensor],
        categorical_codes: torch.Tensor | None = None,
        categorical_table: torch.Tensor | None = None,
        out_rows: tuple[torch.Tensor, int] | None = None,
    ) -> torch.Tensor:
        """Embed E rows.

        Args:
            continuous_inputs: one [E, c_k] tensor per branch.
            categorical_codes: [E] int64 row of `categorical_table` to add after the branch sum (optional).
            categorical_table: [C, D] summed categorical embeddings, one row per code combination.
            out_rows: (rows [E] distinct int64, R): return [R, D] with row e's embedding at rows[e]; the other rows
                hold finite filler values whose gradient must be zero (e.g. masked attention slots).
        """
        num_rows = continuous_inputs[0].shape[0]
        feats, blocks, biases = [], [], []
        for u, branch in zip(continuous_inputs, self.module_list):
            f, w, b = linear_layernorm_features(u, branch[0], branch[1])
            feats.append(f)
            blocks.append(w)
            biases.append(b)
        second = torch.cat([branch[3].weight for branch in self.module_list], dim=-1)  # [D, k·D]
        table = torch.stack([branch[3].bias for branch in self.module_list]).sum(0, keepdim=True)  # [1, D]
        if categorical_table is not None:
            assert categorical_codes is not None
            table = categorical_table + table
        features = torch.cat(feats, dim=-1)
        codes = categorical_codes if categorical_table is not None else None
        if out_rows is not None:  # scatter the few input columns, not the [E, D] output
            rows, num_rows = out_rows
            features = features.new_zeros((num_rows, features.shape[1])).index_copy(0, rows, features)
            if codes is not None:
                codes = codes.new_zeros(num_rows).index_copy_(0, rows, codes)
        # hidden [E, k·D] = relu(features @ block_diag(blocks)ᵀ + biases); the rest in row chunks (edge_mlp.py)
        out = edge_mlp(
            features, torch.block_diag(*blocks), torch.cat(biases), second, table, codes, self.aggr_embed
        )
        assert out.shape[0] == (num_rows if out_rows is None else out_rows[1])
        return out

    def reference_forward(
        self, continuous_inputs: list[torch.Tensor], categorical_inputs: list[torch.Tensor] | None = None
    ) -> torch.Tensor:
        """The official evaluation order (module by module), for tests."""
        out = torch.stack([branch(u) for u, branch in zip(continuous_inputs, self.module_list)]).sum(0)
        if categorical_inputs is not None:
            out = out + torch.stack(categorical_inputs).sum(0)
        return self.aggr_embed(out)
