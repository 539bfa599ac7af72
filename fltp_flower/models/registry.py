"""Model families behind one interface: build, featurise, collate, loss, target prediction.

Names: "hivt-64", "hivt-128" (HiVT presets), "hivt-32" (a smaller CPU preset, not an official size), "hpnet" (official size), "hpnet-small" (CPU preset), and their "-stable" variants (HPNet with the angle_cut_eps option).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from fltp_flower.data.scene import Scene


@dataclass(frozen=True)
class TargetPrediction:
    """Predictions for each scene's target agent, in that agent's frame at the last observed step.

    loc (B, K, T, 2), scale (B, K, T, 2) Laplace b > 0, prob (B, K) mode probabilities,
    y (B, T, 2) ground-truth future in the same frame, valid (B, T) bool.
    """

    loc: torch.Tensor
    scale: torch.Tensor
    prob: torch.Tensor
    y: torch.Tensor
    valid: torch.Tensor


@dataclass(frozen=True)
class ModelFamily:
    """Everything training and evaluation need to know about one model preset."""

    name: str
    build: Callable[..., torch.nn.Module]  # build(dropout=0.1) -> model
    featurize: Callable[[Scene], dict]
    collate: Callable[[list[dict]], dict]
    loss: Callable[[torch.nn.Module, dict], torch.Tensor]
    predict_target: Callable[[torch.nn.Module, dict], TargetPrediction]
    # both from one forward pass: the same values as `loss` and `predict_target` (eval mode: bit for bit)
    loss_and_predict: Callable[[torch.nn.Module, dict], tuple[torch.Tensor, TargetPrediction]]
    feature_version: str  # cache key part: bump when `featurize` changes


def _hivt_loss(y_hat: torch.Tensor, pi: torch.Tensor, batch: dict) -> torch.Tensor:
    """HiVT's training loss of a forward output: y_hat (K, N, T, 4), pi (N, K)."""
    from fltp_flower.models.hivt import targets_in_agent_frame
    from fltp_flower.models.losses import hivt_loss

    reg_mask = ~batch["padding_mask"][:, 20:]
    return hivt_loss(y_hat, pi, targets_in_agent_frame(batch), reg_mask)[0]


def _hivt_predict(y_hat: torch.Tensor, pi: torch.Tensor, batch: dict) -> TargetPrediction:
    """The target agents' part of a forward output."""
    from fltp_flower.models.hivt import targets_in_agent_frame

    idx = batch["agent_index"]
    out = y_hat[:, idx].transpose(0, 1)  # (B, K, T, 4)
    return TargetPrediction(
        loc=out[..., :2],
        scale=out[..., 2:],
        prob=torch.softmax(pi[idx], dim=-1),
        y=targets_in_agent_frame(batch)[idx],
        valid=~batch["padding_mask"][idx, 20:],
    )


def _hivt_loss_and_predict(model: torch.nn.Module, batch: dict) -> tuple[torch.Tensor, TargetPrediction]:
    y_hat, pi = model(batch)
    return _hivt_loss(y_hat, pi, batch), _hivt_predict(y_hat, pi, batch)


def _hivt_family(name: str) -> ModelFamily:
    from fltp_flower.data import hivt_features
    from fltp_flower.models.hivt import HiVT

    return ModelFamily(
        name=name,
        build=lambda dropout=0.1: HiVT.from_preset(name, dropout=dropout),
        featurize=hivt_features.hivt_sample,
        collate=hivt_features.collate_hivt,
        loss=lambda model, batch: _hivt_loss(*model(batch), batch),
        predict_target=lambda model, batch: _hivt_predict(*model(batch), batch),
        loss_and_predict=_hivt_loss_and_predict,
        feature_version=f"hivt-{hivt_features.FEATURE_VERSION}",
    )


def _hpnet_family(name: str) -> ModelFamily:
    from fltp_flower.models.hpnet import features as hpnet_features
    from fltp_flower.models.hpnet.loss import hpnet_loss
    from fltp_flower.models.hpnet.model import HPNet

    def loss(model: torch.nn.Module, batch: dict) -> torch.Tensor:
        return hpnet_loss(model(batch), batch)[0]

    def prediction(model: torch.nn.Module, out: dict[str, torch.Tensor], batch: dict) -> TargetPrediction:
        loc, scale, prob = model.target_outputs(out, batch)
        y, valid = hpnet_features.target_future(batch)
        return TargetPrediction(loc=loc, scale=scale, prob=prob, y=y, valid=valid)

    @torch.no_grad()  # as HPNet.predict_target
    def predict(model: torch.nn.Module, batch: dict) -> TargetPrediction:
        return prediction(model, model(batch), batch)

    def loss_and_predict(model: torch.nn.Module, batch: dict) -> tuple[torch.Tensor, TargetPrediction]:
        out = model(batch)
        return hpnet_loss(out, batch)[0], prediction(model, out, batch)

    return ModelFamily(
        name=name,
        build=lambda dropout=0.1: HPNet.from_preset(name, dropout=dropout),
        featurize=hpnet_features.hpnet_sample,
        collate=hpnet_features.collate_hpnet,
        loss=loss,
        predict_target=predict,
        loss_and_predict=loss_and_predict,
        feature_version=f"hpnet-{hpnet_features.FEATURE_VERSION}",
    )


FAMILIES: dict[str, Callable[[str], ModelFamily]] = {
    "hivt-64": _hivt_family,
    "hivt-128": _hivt_family,
    "hivt-32": _hivt_family,
    "hpnet": _hpnet_family,
    "hpnet-small": _hpnet_family,
    "hpnet-stable": _hpnet_family,  # the named option angle_cut_eps (docs/models.md)
    "hpnet-small-stable": _hpnet_family,
}


def model_family(name: str) -> ModelFamily:
    """The family for a preset name; a clear error listing the names otherwise."""
    if name not in FAMILIES:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(FAMILIES)}")
    return FAMILIES[name](name)
