"""HPNet training loss: the official Huber(proposal) + Huber(refined) + CE(prob), plus our Laplace NLL.

Per agent and historical step t (supervised when visible at the last `num_visible_steps` steps up to t),
the target is positions t+1 … t+F (masked where invisible); the best mode is argmin_k of the summed L2 error
of the *proposal*. Huber = SmoothL1 (β = 1) summed over x, y, averaged over supervised (query, future step)
pairs; CE = −log p_best averaged over supervised queries.
OUR EXTENSION: nll = mean over the same pairs of Σ_{x,y} [log 2b + |y − μ| / b] of the best mode's refined
trajectory, with residuals in the query frame (where b is defined); weight `nll_weight` (0 = official loss).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fltp_flower.models.hpnet.geometry import rotate


def future_targets(position: torch.Tensor, visible: torch.Tensor, num_historical_steps: int, num_future_steps: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """position (N, H + F, 2), visible (N, H + F) -> target (N, H, F, 2), mask (N, H, F): steps t+1 … t+F."""
    window = slice(1, num_historical_steps + num_future_steps)
    target = position[:, window].unfold(1, num_future_steps, 1).transpose(-1, -2)
    mask = visible[:, window].unfold(1, num_future_steps, 1)
    return target[:, :num_historical_steps], mask[:, :num_historical_steps]


def predict_mask(visible: torch.Tensor, num_visible_steps: int) -> torch.Tensor:
    """(N, H) bool: step t supervised when visible at all of t − num_visible_steps + 1 … t."""
    counts = visible.float().unfold(1, num_visible_steps, 1).sum(-1) == num_visible_steps
    pad = torch.zeros(visible.shape[0], num_visible_steps - 1, dtype=torch.bool, device=visible.device)
    return torch.cat([pad, counts], dim=1)


def hpnet_loss(out: dict[str, torch.Tensor], batch: dict, nll_weight: float = 1.0, num_visible_steps: int = 2
               ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """(total loss, parts {propose, refine, prob, nll}) for an `HPNet.forward` output and its batch."""
    propose, refine, prob = out["traj_propose"], out["traj_refine"], out["prob"]
    num_agents, H, _, F_steps, _ = propose.shape
    offset = batch["agent_position"].shape[1] - H - F_steps
    target, mask = future_targets(batch["agent_position"][:, offset:], batch["agent_visible_mask"][:, offset:],
                                  H, F_steps)
    errors = (torch.linalg.vector_norm(propose - target.unsqueeze(2), dim=-1) * mask.unsqueeze(2)).sum(-1)
    best = errors.argmin(dim=-1)  # (N, H)

    def pick(x: torch.Tensor) -> torch.Tensor:
        return torch.gather(x, 2, best.view(num_agents, H, 1, *([1] * (x.dim() - 3))).expand(
            num_agents, H, 1, *x.shape[3:])).squeeze(2)

    supervised = predict_mask(out["query_valid"], num_visible_steps)  # (N, H)
    step_mask = mask & supervised.unsqueeze(-1)  # (N, H, F)
    if not bool(step_mask.any()):
        zero = propose.sum() * 0.0 + refine.sum() * 0.0
        return zero, {"propose": zero, "refine": zero, "prob": zero, "nll": zero}
    best_refine = pick(refine)
    parts = {
        "propose": F.smooth_l1_loss(pick(propose)[step_mask], target[step_mask], reduction="none").sum(-1).mean(),
        "refine": F.smooth_l1_loss(best_refine[step_mask], target[step_mask], reduction="none").sum(-1).mean(),
        "prob": F.nll_loss(torch.log(prob[supervised]), best[supervised]),
    }
    total = parts["propose"] + parts["refine"] + parts["prob"]
    if "scale" in out:
        scale = pick(out["scale"])  # (N, H, F, 2), query frame
        residual = rotate(target - best_refine, -out["query_heading"].unsqueeze(-1))
        nll = (torch.log(2 * scale) + residual.abs() / scale).sum(-1)
        parts["nll"] = nll[step_mask].mean()
        total = total + nll_weight * parts["nll"]
    return total, parts
