"""HiVT training loss (official `HiVT.training_step`, reference/hivt-hpnet-data.md §1.3).

The HPNet loss lives in `fltp_flower/models/hpnet/loss.py`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

SCALE_EPS = 1e-6


def laplace_nll(pred: torch.Tensor, target: torch.Tensor, eps: float = SCALE_EPS) -> torch.Tensor:
    """Element-wise log(2b) + |y − μ| / b for pred [..., 4] = (μ, b), target [..., 2]; b clamped to >= eps
    without affecting its gradient (the official clone + no-grad clamp_)."""
    loc, scale = pred.chunk(2, dim=-1)
    scale = scale.clone()
    with torch.no_grad():
        scale.clamp_(min=eps)
    return torch.log(2 * scale) + torch.abs(target - loc) / scale


def soft_target_cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """mean over rows of Σ_k −target_k log_softmax(logits)_k; logits, target [M, K]."""
    return torch.sum(-target * F.log_softmax(logits, dim=-1), dim=-1).mean()


def best_mode_by_ade(
    y_hat: torch.Tensor, y: torch.Tensor, reg_mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """l2_norm [F, N] = Σ_t ‖μ_{k,i,t} − y_{i,t}‖ over valid steps, and best_mode [N] = its argmin over k."""
    l2_norm = (torch.norm(y_hat[..., :2] - y, p=2, dim=-1) * reg_mask).sum(dim=-1)
    return l2_norm, l2_norm.argmin(dim=0)


def hivt_loss(
    y_hat: torch.Tensor, pi: torch.Tensor, y_agent_frame: torch.Tensor, reg_mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(loss, reg_loss, cls_loss) with loss = reg_loss + cls_loss.

    Args:
        y_hat: [F, N, H, 4] (μx, μy, bx, by); pi: [N, F] logits; y_agent_frame: [N, H, 2] targets in each agent's
        frame (`targets_in_agent_frame`); reg_mask: [N, H] bool, True where the future step is observed.
    reg_loss: Laplace NLL of each agent's best mode (min summed L2 over its valid steps), averaged over all valid
    (agent, step, coordinate). cls_loss: soft-target CE against softmax_k(−l2_norm / valid_steps) (detached) over
    agents with >= 1 valid step. A batch without any valid step gives zeros (the official would give NaN).
    """
    reg_mask = reg_mask.bool()
    num_nodes = y_hat.shape[1]
    l2_norm, best_mode = best_mode_by_ade(y_hat, y_agent_frame, reg_mask)
    y_hat_best = y_hat[best_mode, torch.arange(num_nodes, device=y_hat.device)]  # [N, H, 4]
    zero = y_hat.sum() * 0.0
    if bool(reg_mask.any()):
        reg_loss = laplace_nll(y_hat_best[reg_mask], y_agent_frame[reg_mask]).mean()
    else:
        reg_loss = zero
    valid_steps = reg_mask.sum(dim=-1)
    cls_mask = valid_steps > 0
    if bool(cls_mask.any()):
        soft_target = F.softmax(-l2_norm[:, cls_mask] / valid_steps[cls_mask], dim=0).t().detach()
        cls_loss = soft_target_cross_entropy(pi[cls_mask], soft_target)
    else:
        cls_loss = zero + pi.sum() * 0.0
    return reg_loss + cls_loss, reg_loss, cls_loss
