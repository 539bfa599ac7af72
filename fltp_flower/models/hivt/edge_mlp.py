"""Row-chunked evaluation of the HiVT message MLP over many edges, as one autograd node.

    out = LN1(W3 · relu(LN0(relu(F W1ᵀ + b1) W2ᵀ + table[code])) + b3)      F [E, K] -> out [E, D]

is `MultipleInputEmbedding`'s fast path after its closed-form first Linear+LayerNorm (see embedding.py). Autograd
would keep ~six [E, ·] activations (the [E, H1] hidden, H1 = k·D, among them) and run every op over all E rows,
each result a freshly mapped buffer. Here forward and backward walk the rows in cache-sized chunks: the forward
keeps F, the pre-LayerNorm activations s = LN0's input and p = LN1's input [E, D] and the LayerNorm statistics
[E, 1]; the backward recomputes each chunk's hidden (a K-wide GEMM, K ≤ 7) and post-ReLU activations with the same
ops. Same function and gradient as autograd up to float summation order.
"""

from __future__ import annotations

import torch

CHUNK_ROWS = 4096
_aten = torch.ops.aten
_MASK = [True, True, True]


class _EdgeMLP(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features, codes, w1, b1, w2, table, weight0, bias0, w3, b3, weight1, bias1, eps0, eps1):
        rows, dim = features.shape[0], w2.shape[0]
        out, s_all, p_all = (features.new_empty((rows, dim)) for _ in range(3))
        mean1, rstd1 = features.new_empty((rows, 1)), features.new_empty((rows, 1))
        for lo in range(0, rows, CHUNK_ROWS):
            hi = min(lo + CHUNK_ROWS, rows)
            hidden = torch.addmm(b1, features[lo:hi], w1.t()).relu_()
            shift = table[0] if codes is None else table.index_select(0, codes[lo:hi])
            s = torch.addmm(shift, hidden, w2.t(), out=s_all[lo:hi])
            a = torch.native_layer_norm(s, (dim,), weight0, bias0, eps0)[0].relu_()
            p = torch.addmm(b3, a, w3.t(), out=p_all[lo:hi])
            out[lo:hi], mean1[lo:hi], rstd1[lo:hi] = torch.native_layer_norm(p, (dim,), weight1, bias1, eps1)
        ctx.save_for_backward(features, w1, b1, w2, table, weight0, bias0, w3, weight1, bias1)
        ctx.codes, ctx.eps0 = codes, eps0
        ctx.activations = (s_all, p_all, mean1, rstd1)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        features, w1, b1, w2, table, weight0, bias0, w3, weight1, bias1 = ctx.saved_tensors
        codes, eps0 = ctx.codes, ctx.eps0
        s_all, p_all, mean1, rstd1 = ctx.activations
        rows, dim = grad_out.shape
        need_features = ctx.needs_input_grad[0]
        grad_features = torch.empty_like(features) if need_features else None
        g_w1t, g_w2t, g_w3t = (w.new_zeros(w.t().shape) for w in (w1, w2, w3))
        g_b1, g_table, g_b3 = torch.zeros_like(b1), torch.zeros_like(table), torch.zeros_like(w3[:, 0])
        g_weight0, g_bias0 = torch.zeros_like(weight0), torch.zeros_like(bias0)
        g_weight1, g_bias1 = torch.zeros_like(weight1), torch.zeros_like(bias1)
        for lo in range(0, rows, CHUNK_ROWS):
            hi = min(lo + CHUNK_ROWS, rows)
            f, s = features[lo:hi], s_all[lo:hi]
            hidden = torch.addmm(b1, f, w1.t()).relu_()
            y0, mean0, rstd0 = torch.native_layer_norm(s, (dim,), weight0, bias0, eps0)
            a = y0.relu_()
            g_p, gw, gb = _aten.native_layer_norm_backward(
                grad_out[lo:hi], p_all[lo:hi], [dim], mean1[lo:hi], rstd1[lo:hi], weight1, bias1, _MASK
            )
            g_weight1 += gw
            g_bias1 += gb
            g_w3t.addmm_(a.t(), g_p)
            g_b3 += g_p.sum(0)
            g_a = _aten.threshold_backward(torch.mm(g_p, w3), a, 0.0)
            g_s, gw, gb = _aten.native_layer_norm_backward(g_a, s, [dim], mean0, rstd0, weight0, bias0, _MASK)
            g_weight0 += gw
            g_bias0 += gb
            g_w2t.addmm_(hidden.t(), g_s)
            if codes is None:
                g_table[0] += g_s.sum(0)
            else:
                g_table.index_add_(0, codes[lo:hi], g_s)
            g_hidden = _aten.threshold_backward(torch.mm(g_s, w2), hidden, 0.0)
            g_w1t.addmm_(f.t(), g_hidden)
            g_b1 += g_hidden.sum(0)
            if need_features:
                torch.mm(g_hidden, w1, out=grad_features[lo:hi])
        grads = (g_w1t.t(), g_b1, g_w2t.t(), g_table, g_weight0, g_bias0, g_w3t.t(), g_b3, g_weight1, g_bias1)
        return grad_features, None, *grads, None, None


def edge_mlp(
    features: torch.Tensor,
    w1: torch.Tensor,
    b1: torch.Tensor,
    w2: torch.Tensor,
    table: torch.Tensor,
    codes: torch.Tensor | None,
    aggr_embed: torch.nn.Sequential,
) -> torch.Tensor:
    """[E, D] = LN1(W3 relu(LN0(relu(F w1ᵀ + b1) w2ᵀ + table[codes])) + b3).

    Args: features [E, K]; w1 [H1, K]; b1 [H1]; w2 [D, H1]; table [C, D] rows added after the second GEMM
    (codes [E] int64 picks one per row; codes None: table is [1, D], a bias); aggr_embed the official
    (LayerNorm LN0, ReLU, Linear W3/b3, LayerNorm LN1).
    """
    norm0, linear3, norm1 = aggr_embed[0], aggr_embed[2], aggr_embed[3]
    return _EdgeMLP.apply(
        features,
        codes,
        w1,
        b1,
        w2,
        table,
        norm0.weight,
        norm0.bias,
        linear3.weight,
        linear3.bias,
        norm1.weight,
        norm1.bias,
        norm0.eps,
        norm1.eps,
    )
