"""HPNet (Tang et al., CVPR 2024) in plain torch: features, model, loss. See `model.py` for frames/extension."""

from __future__ import annotations

from fltp_flower.models.hpnet.features import augment, collate_hpnet, hpnet_sample, target_future
from fltp_flower.models.hpnet.loss import hpnet_loss
from fltp_flower.models.hpnet.model import HPNet, HPNetConfig, hpnet_official, hpnet_small

__all__ = [
    "HPNet", "HPNetConfig", "augment", "collate_hpnet", "hpnet_loss", "hpnet_official", "hpnet_sample",
    "hpnet_small", "target_future",
]
