"""HiVT (ZikangZhou/HiVT re-implemented in plain torch, official parameter names)."""

from fltp_flower.models.hivt.model import (
    PRESETS,
    HiVT,
    HiVTConfig,
    hivt64,
    hivt128,
    rotation_matrices,
    targets_in_agent_frame,
)
from fltp_flower.models.hivt.official import export_official_state_dict, load_official_checkpoint

__all__ = [
    "PRESETS",
    "HiVT",
    "HiVTConfig",
    "export_official_state_dict",
    "hivt64",
    "hivt128",
    "load_official_checkpoint",
    "rotation_matrices",
    "targets_in_agent_frame",
]
