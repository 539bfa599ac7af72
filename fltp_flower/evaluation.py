"""Reference predictors evaluated with the same metrics as the models, and a model's metrics beside them."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from fltp_flower.corpus import Corpus, validation_samples
from fltp_flower.data.hivt_features import collate_hivt, constant_velocity_prediction
from fltp_flower.models.hivt import targets_in_agent_frame
from fltp_flower.models.metrics import MetricSums
from fltp_flower.models.registry import ModelFamily, model_family
from fltp_flower.training import evaluate


@torch.no_grad()
def constant_velocity_metrics(hivt_samples: Sequence[dict], strata: Sequence[str] | None = None,
                              batch_size: int = 64) -> dict[str, float]:
    """Metrics of the constant-velocity baseline (last observed velocity, one mode with probability 1 and
    unit Laplace scale) on HiVT samples: the floor every trained model must beat."""
    sums = MetricSums()
    for start in range(0, len(hivt_samples), batch_size):
        batch = collate_hivt(list(hivt_samples[start : start + batch_size]))
        idx = batch["agent_index"]
        loc = constant_velocity_prediction(batch)[idx].unsqueeze(1)  # (B, 1, 30, 2)
        y = targets_in_agent_frame(batch)[idx]
        valid = ~batch["padding_mask"][idx, 20:]
        group = None if strata is None else list(strata[start : start + batch_size])
        sums.update(loc, torch.ones_like(loc), torch.ones(loc.shape[0], 1), y, valid, strata=group)
    return sums.compute()


def model_and_cv_metrics(corpus: Corpus, family: ModelFamily, model: torch.nn.Module, val_ids: list[str],
                         strata: list[str], batch_size: int = 32
                         ) -> tuple[dict[str, float], dict[str, float], list[dict], list[str]]:
    """(the model's metrics, constant velocity's, the model's validation samples, their strata) on the validation
    scenes `val_ids` (a bad file left out); constant velocity reads HiVT's fields, so it gets HiVT samples."""
    val, val_strata = validation_samples(corpus, family, val_ids, strata)
    cv_val, cv_strata = ((val, val_strata) if family.name.startswith("hivt")
                         else validation_samples(corpus, model_family("hivt-64"), val_ids, strata))
    return (evaluate(family, model, val, batch_size, val_strata), constant_velocity_metrics(cv_val, cv_strata),
            val, val_strata)
