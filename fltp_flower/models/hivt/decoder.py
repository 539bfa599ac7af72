"""HiVT MLP decoder (official `MLPDecoder`, uncertain=True): Laplace location/scale per mode and mode logits."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fltp_flower.models.hivt.embedding import init_weights


class MLPDecoder(nn.Module):
    """local [N, D], global [F, N, D] -> y_hat [F, N, H, 4] (μx, μy, bx, by), pi [N, F] logits."""

    def __init__(
        self,
        local_channels: int,
        global_channels: int,
        future_steps: int,
        num_modes: int,
        min_scale: float = 1e-3,
    ) -> None:
        super().__init__()
        self.input_size = global_channels
        self.hidden_size = local_channels
        self.future_steps = future_steps
        self.num_modes = num_modes
        self.min_scale = min_scale
        hidden, both = self.hidden_size, self.input_size + self.hidden_size
        self.aggr_embed = nn.Sequential(nn.Linear(both, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True))
        self.loc = nn.Sequential(
            nn.Linear(hidden, hidden),
            nn.LayerNorm(hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, future_steps * 2),
        )
        self.scale = nn.Sequential(
            nn.Linear(hidden, hidden),
            nn.LayerNorm(hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, future_steps * 2),
        )
        self.pi = nn.Sequential(
            nn.Linear(both, hidden),
            nn.LayerNorm(hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.LayerNorm(hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, 1),
        )
        self.apply(init_weights)

    def forward(
        self, local_embed: torch.Tensor, global_embed: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        local = local_embed.expand(self.num_modes, *local_embed.shape)
        pi = self.pi(torch.cat((local, global_embed), dim=-1)).squeeze(-1).t()  # [N, F]
        out = self.aggr_embed(torch.cat((global_embed, local), dim=-1))
        loc = self.loc(out).view(self.num_modes, -1, self.future_steps, 2)
        scale = F.elu(self.scale(out), alpha=1.0).view(self.num_modes, -1, self.future_steps, 2) + 1.0
        return torch.cat((loc, scale + self.min_scale), dim=-1), pi
