"""Official HiVT checkpoints (PyTorch Lightning .ckpt of ZikangZhou/HiVT) <-> our HiVT.

Name mapping (official state_dict key -> ours): the identity for every parameter. Our modules carry the official
attribute names (e.g. `local_encoder.aa_encoder.center_embed.embed.0.weight`,
`local_encoder.temporal_encoder.transformer_encoder.layers.0.self_attn.in_proj_weight`), so nothing is renamed.
The one exception:

| official key                                   | ours                                                    |
| ---------------------------------------------- | ------------------------------------------------------- |
| local_encoder.temporal_encoder.attn_mask [S,S] | not stored (causal attention is built in); checked to   |
|                                                | be the causal mask, then dropped                        |

Keys may carry a `model.` prefix (other Lightning wrappers); it is stripped. Missing, unexpected or mis-shaped
keys raise `OfficialCheckpointError` listing them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from fltp_flower.models.hivt.model import HiVT, HiVTConfig

RENAMES: dict[str, str] = {}  # official -> ours; empty: the names are identical
ATTN_MASK_KEY = "local_encoder.temporal_encoder.attn_mask"


class OfficialCheckpointError(ValueError):
    """A checkpoint that does not match the HiVT architecture."""


def causal_attn_mask(length: int) -> torch.Tensor:
    """The official `generate_square_subsequent_mask`: 0 on and below the diagonal, −inf above. [S, S]."""
    return torch.full((length, length), float("-inf")).triu(1)


def export_official_state_dict(model: HiVT) -> dict[str, torch.Tensor]:
    """Our weights under the official keys (incl. the attn_mask buffer), loadable into the official HiVT."""
    inverse = {ours: official for official, ours in RENAMES.items()}
    out = {inverse.get(k, k): v.detach().clone() for k, v in model.state_dict().items()}
    out[ATTN_MASK_KEY] = causal_attn_mask(model.config.historical_steps + 1)
    return out


def _infer_config(ckpt: dict[str, Any], state: dict[str, torch.Tensor]) -> HiVTConfig:
    hparams = ckpt.get("hyper_parameters") or ckpt.get("hparams")
    if hparams:
        return HiVTConfig.from_hparams(hparams)
    key = "local_encoder.aa_encoder.bos_token"
    if key not in state:
        raise OfficialCheckpointError(f"no hyper_parameters and no {key}: cannot infer the preset")
    steps, dim = state[key].shape
    layers = {
        k.split(".")[4]
        for k in state
        if k.startswith("local_encoder.temporal_encoder.transformer_encoder.layers.")
    }
    glayers = {k.split(".")[2] for k in state if k.startswith("global_interactor.global_interactor_layers.")}
    modes = state["global_interactor.multihead_proj.weight"].shape[0] // dim
    future = state["decoder.loc.3.weight"].shape[0] // 2
    return HiVTConfig(
        historical_steps=steps,
        embed_dim=dim,
        num_temporal_layers=len(layers),
        num_global_layers=len(glayers),
        num_modes=modes,
        future_steps=future,
    )


def load_official_checkpoint(path: str | Path, model: HiVT | None = None) -> HiVT:
    """Load an official Lightning checkpoint (ckpt['state_dict'], hparams in ckpt['hyper_parameters']).

    Builds the model from the checkpoint's hparams unless `model` is given (then its config must fit).
    """
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict):
        raise OfficialCheckpointError(f"{path}: not a checkpoint dict")
    raw = ckpt.get("state_dict", ckpt)
    state = {k.removeprefix("model."): v for k, v in raw.items()}
    config = _infer_config(ckpt, state)
    model = model if model is not None else HiVT(config)
    if ATTN_MASK_KEY in state:
        mask = state.pop(ATTN_MASK_KEY)
        expected = causal_attn_mask(model.config.historical_steps + 1)
        if mask.shape != expected.shape or not torch.equal(mask.float(), expected):
            raise OfficialCheckpointError(
                f"{path}: {ATTN_MASK_KEY} is not the causal mask of length {expected.shape[0]}"
            )
    mapped = {RENAMES.get(k, k): v for k, v in state.items()}
    ours = model.state_dict()
    missing = sorted(set(ours) - set(mapped))
    unexpected = sorted(set(mapped) - set(ours))
    shapes = sorted(
        f"{k}: checkpoint {tuple(mapped[k].shape)} vs model {tuple(ours[k].shape)}"
        for k in set(ours) & set(mapped)
        if mapped[k].shape != ours[k].shape
    )
    if missing or unexpected or shapes:
        raise OfficialCheckpointError(
            f"{path}: checkpoint does not match HiVT(embed_dim={model.config.embed_dim}): "
            f"missing {missing[:10]}{'...' if len(missing) > 10 else ''}, "
            f"unexpected {unexpected[:10]}{'...' if len(unexpected) > 10 else ''}, shape mismatches {shapes[:10]}"
        )
    model.load_state_dict(mapped, strict=True)
    return model
