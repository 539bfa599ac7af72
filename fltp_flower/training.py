"""Local training, evaluation and selection values: one implementation for the ClientApp and the central trainer.

A "sample" is one preprocessed scene (a dict of arrays made by the model family's featuriser); a loader
yields collated batches. Every function takes the model family (`ModelFamily`) explicitly.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from fltp_flower.models.metrics import MetricSums
from fltp_flower.models.optim import decay_groups
from fltp_flower.models.registry import ModelFamily


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of one ClientUpdate (SPEC §3): a fresh AdamW per call."""

    epochs: int = 1
    batch_size: int = 32
    lr: float = 5e-4
    weight_decay: float = 1e-4
    grad_clip: float = 0.0  # 0 = no clipping (the official HiVT does not clip)
    proximal_mu: float = 0.0  # FedProx: + mu/2 ||w - w_global||^2 on the loss minimised (0 = plain FedAvg)


@dataclass(frozen=True)
class TrainResult:
    """What a client reports after local training (scalars only)."""

    loss: float  # mean training loss over the steps of the last epoch
    num_examples: int  # K_c, scenes used
    duration_s: float
    steps: int


def default_device() -> torch.device:
    """CUDA when present, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def device_of(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


def make_optimizer(model: torch.nn.Module, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW (β = 0.9, 0.999; ε = 1e-8) with the official decay groups (no decay on biases/norms/embeddings)."""
    return torch.optim.AdamW(decay_groups(model, weight_decay), lr=lr, betas=(0.9, 0.999), eps=1e-8)


def batches(
    family: ModelFamily, samples: Sequence[dict], batch_size: int, shuffle: bool, seed: int
) -> Iterable[dict]:
    """Collated batches over `samples`; the order is a function of `seed` only."""
    order = np.arange(len(samples))
    if shuffle:
        order = np.random.default_rng(seed).permutation(len(samples))
    for start in range(0, len(samples), batch_size):
        yield family.collate([samples[i] for i in order[start : start + batch_size]])


def to_device(batch: dict, device: torch.device) -> dict:
    if device.type == "cpu":
        return batch
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def run_epoch(
    family: ModelFamily,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    samples: Sequence[dict],
    batch_size: int,
    seed: int,
    grad_clip: float = 0.0,
    progress: object | None = None,
    penalty: Callable[[], torch.Tensor] | None = None,
) -> tuple[float, int]:
    """One shuffled pass of training; returns (scene-weighted mean loss, number of steps). `penalty()` (FedProx's
    proximal term) is added to each step's objective, not to the loss reported."""
    model.train()
    device = device_of(model)
    total, count, steps = 0.0, 0, 0
    for batch in batches(family, samples, batch_size, shuffle=True, seed=seed):
        batch = to_device(batch, device)
        optimizer.zero_grad(set_to_none=True)
        loss = family.loss(model, batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite training loss {loss.item()} at step {steps}")
        (loss + penalty() if penalty is not None else loss).backward()
        if grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        optimizer.step()
        n = int(batch["num_graphs"])
        total += float(loss.detach()) * n
        count += n
        steps += 1
        if progress is not None:
            progress.update(n)  # type: ignore[attr-defined]
    return total / max(count, 1), steps


def train_local(
    family: ModelFamily, model: torch.nn.Module, samples: Sequence[dict], cfg: TrainConfig, seed: int
) -> TrainResult:
    """ClientUpdate: E epochs of AdamW over the client's samples, a fresh optimiser per call (with FedProx's
    proximal term toward the weights it starts from when `cfg.proximal_mu` > 0)."""
    if not samples:
        raise ValueError("train_local: the client has no training samples")
    start = time.perf_counter()
    torch.manual_seed(seed)  # dropout masks
    optimizer = make_optimizer(model, cfg.lr, cfg.weight_decay)
    penalty = proximal_term(model, cfg.proximal_mu) if cfg.proximal_mu > 0 else None
    loss, steps = math.nan, 0
    for epoch in range(cfg.epochs):
        loss, n = run_epoch(family, model, optimizer, samples, cfg.batch_size, seed + epoch, cfg.grad_clip,
                            penalty=penalty)
        steps += n
    return TrainResult(loss=loss, num_examples=len(samples), duration_s=time.perf_counter() - start, steps=steps)


def proximal_term(model: torch.nn.Module, mu: float) -> Callable[[], torch.Tensor]:
    """FedProx's (mu / 2) ||w - w_0||² over the trainable parameters, w_0 = their values now (the global model)."""
    params = [p for p in model.parameters() if p.requires_grad]
    anchor = [p.detach().clone() for p in params]

    def term() -> torch.Tensor:
        return 0.5 * mu * sum(torch.sum((p - a) ** 2) for p, a in zip(params, anchor, strict=True))

    return term


@torch.no_grad()
def evaluate(
    family: ModelFamily,
    model: torch.nn.Module,
    samples: Sequence[dict],
    batch_size: int = 32,
    strata: Sequence[str] | None = None,
) -> dict[str, float]:
    """Target-agent metrics (SPEC §2) over `samples`, overall and per stratum when `strata` (one per sample)."""
    model.eval()
    device = device_of(model)
    sums = MetricSums()
    for start in range(0, len(samples), batch_size):
        batch = to_device(family.collate(list(samples[start : start + batch_size])), device)
        pred = family.predict_target(model, batch)
        group = None if strata is None else list(strata[start : start + batch_size])
        sums.update(pred.loc, pred.scale, pred.prob, pred.y, pred.valid, strata=group)
    return sums.compute()


@torch.no_grad()
def selection_values(
    family: ModelFamily, model: torch.nn.Module, samples: Sequence[dict], batch_size: int = 32
) -> dict[str, float]:
    """One pass under the given weights: mean NLL and mean AU of the target agents (FLTP-NLL / FLTP-AU), and
    the mean training loss (High Loss, FLTP-DR), each averaged over scenes. Eval mode (no dropout)."""
    model.eval()
    device = device_of(model)
    sums = MetricSums()
    loss_total, count = 0.0, 0
    for start in range(0, len(samples), batch_size):
        batch = to_device(family.collate(list(samples[start : start + batch_size])), device)
        loss, pred = family.loss_and_predict(model, batch)  # one forward pass for both
        sums.update(pred.loc, pred.scale, pred.prob, pred.y, pred.valid)
        n = int(batch["num_graphs"])
        loss_total += float(loss) * n
        count += n
    metrics = sums.compute()
    return {"nll": metrics["NLL"], "au": metrics["AU"], "loss": loss_total / max(count, 1), "num-examples": count}
