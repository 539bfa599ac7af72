"""HPNet (Tang et al., CVPR 2024), a plain-torch re-implementation of XiaolongTang23/HPNet (HPNet-Argoverse).

`HPNet.MapEncoder` and `HPNet.Backbone` mirror the official modules parameter-for-parameter (same names,
shapes and maths; `hpnet_official()` has 4,069,881 parameters without our extension).

OUR EXTENSION (not in the official HPNet): `laplace_scale_head`, a TwoLayerMLP on the refinement embedding
giving a Laplace scale b = ELU(·) + 1 + 1e-3 of shape (K, F, 2) per query, expressed in the query's frame
(agent i's position and heading at step t). It makes NLL and AU (SPEC §2) defined for HPNet; the loss adds
the Laplace NLL of the best mode (see `loss.py`). `laplace_scale=False` gives the official model exactly.

Frames: every trajectory in `forward`'s output is in the batch frame (city frame minus each scene's
`origin`, see `features.py`). `predict_target` returns the target agent's prediction at the LAST historical
step in the target agent's frame: relative to its step-19 position and rotated by its step-19 heading
(`agent_heading[:, 19]`, the direction of its 18->19 displacement), like HiVT's outputs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import torch
from torch import nn

from fltp_flower.data.scene import HISTORICAL_STEPS
from fltp_flower.models.hpnet.backbone import Backbone
from fltp_flower.models.hpnet.geometry import STABLE_ANGLE_CUT_EPS, traj_to_local
from fltp_flower.models.hpnet.layers import TwoLayerMLP, init_weights
from fltp_flower.models.hpnet.map_encoder import MapEncoder

MIN_SCALE = 1e-3


@dataclass(frozen=True)
class HPNetConfig:
    """Hyper-parameters (official Argoverse defaults). num_historical_steps < 20 uses the last steps only."""

    hidden_dim: int = 128
    num_historical_steps: int = 20
    num_future_steps: int = 30
    pos_duration: int = 20
    pred_duration: int = 20
    a2a_radius: float = 50.0
    l2a_radius: float = 50.0
    num_visible_steps: int = 2
    num_modes: int = 6
    num_attn_layers: int = 2
    num_hops: int = 4
    num_heads: int = 8
    dropout: float = 0.1
    laplace_scale: bool = True  # our extension (see module docstring)
    checkpoint_lanes: bool = False  # recompute lane attention in backward (less memory, same results)
    angle_cut_eps: float = 0.0  # 0 = the official branch cut of the relative angles; > 0 (the named option, e.g.
    # geometry.STABLE_ANGLE_CUT_EPS) moves it off the exact ±π direction of collinear inputs (docs/models.md)


def hpnet_official(**overrides: object) -> HPNetConfig:
    """The official HPNet-Argoverse configuration (hidden 128, 8 heads, 2 attention layers, 20 steps)."""
    return replace(HPNetConfig(), **overrides)


def hpnet_small(**overrides: object) -> HPNetConfig:
    """CPU preset for federated runs: hidden 32, 4 heads, 1 attention layer, queries at the last 10 steps.

    The official code supports any num_historical_steps (its INTERACTION model uses 10).
    """
    base = HPNetConfig(hidden_dim=32, num_heads=4, num_attn_layers=1, num_historical_steps=10,
                       pos_duration=10, pred_duration=10)
    return replace(base, **overrides)


def _stable(preset):  # the named option: the branch cut moved off ±π (rotation invariant, not the official maths)
    return lambda **overrides: preset(**{"angle_cut_eps": STABLE_ANGLE_CUT_EPS, **overrides})


PRESETS = {"hpnet": hpnet_official, "hpnet-small": hpnet_small,
           "hpnet-stable": _stable(hpnet_official), "hpnet-small-stable": _stable(hpnet_small)}


class HPNet(nn.Module):
    """forward(batch) -> dict (see `Backbone.forward`, plus `scale` (N, H, K, F, 2) with the extension)."""

    def __init__(self, config: HPNetConfig | None = None, seed: int = 0) -> None:
        super().__init__()
        self.config = config = config or HPNetConfig()
        if config.num_historical_steps > HISTORICAL_STEPS:
            raise ValueError(f"num_historical_steps must be <= {HISTORICAL_STEPS}")
        self.Backbone = Backbone(
            hidden_dim=config.hidden_dim,
            num_historical_steps=config.num_historical_steps,
            num_future_steps=config.num_future_steps,
            pos_duration=config.pos_duration,
            pred_duration=config.pred_duration,
            a2a_radius=config.a2a_radius,
            l2a_radius=config.l2a_radius,
            num_attn_layers=config.num_attn_layers,
            num_modes=config.num_modes,
            num_heads=config.num_heads,
            dropout=config.dropout,
            checkpoint_lanes=config.checkpoint_lanes,
            angle_cut_eps=config.angle_cut_eps,
        )
        self.MapEncoder = MapEncoder(config.hidden_dim, config.num_hops, config.num_heads, config.dropout,
                                     config.angle_cut_eps)
        if config.laplace_scale:
            d = config.hidden_dim
            self.laplace_scale_head = TwoLayerMLP(d, d, config.num_future_steps * 2)
        generator = torch.Generator().manual_seed(seed)
        for module in self.modules():
            init_weights(module, generator)

    @classmethod
    def from_preset(cls, name: str, seed: int = 0, **overrides: object) -> HPNet:
        """"hpnet" (official size), "hpnet-small", or their "-stable" variants (`angle_cut_eps`); overrides (e.g. dropout=0.0) replace config fields."""
        if name not in PRESETS:
            raise ValueError(f"unknown HPNet preset {name!r}; choose one of {sorted(PRESETS)}")
        return cls(PRESETS[name](**overrides), seed=seed)

    def hparams(self) -> dict:
        return asdict(self.config)

    def crop(self, batch: dict) -> dict:
        """The batch restricted to the last num_historical_steps historical steps (+ the future)."""
        offset = HISTORICAL_STEPS - self.config.num_historical_steps
        if offset == 0:
            return batch
        out = dict(batch)
        for key in ("agent_position", "agent_visible_mask", "agent_heading", "agent_length"):
            out[key] = batch[key][:, offset:]
        return out

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        batch = self.crop(batch)
        out = self.Backbone(batch, self.MapEncoder(batch))
        if self.config.laplace_scale:
            raw = self.laplace_scale_head(out["refine_embs"])
            shape = (*raw.shape[:-1], self.config.num_future_steps, 2)
            out["scale"] = nn.functional.elu(raw).reshape(shape) + 1.0 + MIN_SCALE
        return out

    @torch.no_grad()
    def predict_target(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per scene target agent at the last historical step, in its own frame (see module docstring).

        Returns loc (B, K, F, 2), scale (B, K, F, 2) (ones if the extension is off), prob (B, K).
        """
        return self.target_outputs(self(batch), batch)

    def target_outputs(
        self, out: dict[str, torch.Tensor], batch: dict
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`predict_target` from an existing forward output (keeps gradients)."""
        idx = batch["agent_index"]
        loc = out["traj_refine"][idx, -1]  # (B, K, F, 2), batch frame
        frame_pos = out["query_position"][idx, -1].unsqueeze(1)  # (B, 1, 2)
        frame_heading = out["query_heading"][idx, -1].unsqueeze(1).expand(-1, loc.shape[1])
        loc = traj_to_local(loc, frame_pos, frame_heading)
        scale = out["scale"][idx, -1] if "scale" in out else torch.ones_like(loc)
        return loc, scale, out["prob"][idx, -1]
