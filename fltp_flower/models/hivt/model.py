"""HiVT (Zhou et al., CVPR 2022): local encoder -> global interactor -> MLP decoder.

`HiVT(batch) -> (y_hat [F, N, H, 4], pi [N, F])`: per mode F, agent N and future step H the Laplace location
(μx, μy) and scale (bx, by) > 0, in each agent's own frame (rotated by its `rotate_angles`) relative to its
position at the last historical step; pi are mode logits. The batch follows the HiVT batch contract
(`fltp_flower.data.hivt_features`); it is never mutated (use `targets_in_agent_frame(batch)` for the targets).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import torch
from torch import nn

from fltp_flower.models.hivt.decoder import MLPDecoder
from fltp_flower.models.hivt.global_interactor import GlobalInteractor
from fltp_flower.models.hivt.local_encoder import LocalEncoder


@dataclass(frozen=True)
class HiVTConfig:
    """The official hyperparameters (names as in `hparams.yaml`); defaults = HiVT-64."""

    historical_steps: int = 20
    future_steps: int = 30
    num_modes: int = 6
    rotate: bool = True
    node_dim: int = 2
    edge_dim: int = 2
    embed_dim: int = 64
    num_heads: int = 8
    dropout: float = 0.1
    num_temporal_layers: int = 4
    num_global_layers: int = 3
    local_radius: float = 50.0

    @classmethod
    def from_hparams(cls, hparams: dict[str, Any]) -> HiVTConfig:
        """Keep the known keys of an official hparams dict (extra keys such as lr, parallel are ignored)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in dict(hparams).items() if k in names})


PRESETS: dict[str, HiVTConfig] = {
    "hivt-64": HiVTConfig(embed_dim=64),
    "hivt-128": HiVTConfig(embed_dim=128),
    # not an official size: a CPU preset tried for the small studies (docs/experiments.md: too slow to learn)
    "hivt-32": HiVTConfig(embed_dim=32, num_heads=4, num_temporal_layers=2, num_global_layers=2),
}


def rotation_cos_sin(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin [N] of each agent's rotate angle."""
    angles = batch["rotate_angles"]
    return torch.cos(angles), torch.sin(angles)


def rotation_matrices(batch: dict) -> torch.Tensor:
    """[N, 2, 2] official rotate_mat = [[cos, −sin], [sin, cos]]; vectors are rotated as rows: v @ R."""
    cos, sin = rotation_cos_sin(batch)
    return torch.stack((torch.stack((cos, -sin), -1), torch.stack((sin, cos), -1)), -2)


def targets_in_agent_frame(batch: dict) -> torch.Tensor:
    """[N, H, 2] = y @ R_i per agent (the official rotates data.y in place; this returns a new tensor)."""
    return torch.bmm(batch["y"], rotation_matrices(batch))


class HiVT(nn.Module):
    """HiVT with the official submodule / parameter names (local_encoder, global_interactor, decoder)."""

    def __init__(self, config: HiVTConfig | None = None, **overrides: Any) -> None:
        super().__init__()
        config = replace(config or HiVTConfig(), **overrides)
        if not config.rotate:
            raise NotImplementedError(
                "only rotate=True (the official setting of both presets) is implemented"
            )
        if config.embed_dim % config.num_heads:
            raise ValueError(f"embed_dim {config.embed_dim} is not divisible by num_heads {config.num_heads}")
        self.config = config
        c = config
        self.local_encoder = LocalEncoder(
            c.historical_steps,
            c.node_dim,
            c.edge_dim,
            c.embed_dim,
            c.num_heads,
            c.dropout,
            c.num_temporal_layers,
            c.local_radius,
        )
        self.global_interactor = GlobalInteractor(
            c.historical_steps,
            c.embed_dim,
            c.edge_dim,
            c.num_modes,
            c.num_heads,
            c.num_global_layers,
            c.dropout,
        )
        self.decoder = MLPDecoder(c.embed_dim, c.embed_dim, c.future_steps, c.num_modes)

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> HiVT:
        """ "hivt-64" (653,369 parameters) or "hivt-128" (2,559,993), optionally with e.g. dropout=0.0."""
        if name not in PRESETS:
            raise ValueError(f"unknown HiVT preset {name!r}; choose one of {sorted(PRESETS)}")
        return cls(PRESETS[name], **overrides)

    def forward(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        cos, sin = rotation_cos_sin(batch)
        local_embed = self.local_encoder(batch, cos, sin)
        global_embed = self.global_interactor(batch, local_embed, cos, sin)
        return self.decoder(local_embed, global_embed)


def hivt64(**overrides: Any) -> HiVT:
    return HiVT.from_preset("hivt-64", **overrides)


def hivt128(**overrides: Any) -> HiVT:
    return HiVT.from_preset("hivt-128", **overrides)
