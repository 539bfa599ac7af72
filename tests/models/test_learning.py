"""Learning is real: centralized HiVT-64 on the built-in synthetic city — the loss falls and, after a short
training, the predictions beat the constant-velocity baseline on minADE and minFDE (on the scenes it trained on;
docs/models.md reports the held-out figures of a longer run)."""

from __future__ import annotations

import pytest
import torch

from fltp_flower.corpus import metadata, open_corpus, samples
from fltp_flower.evaluation import constant_velocity_metrics
from fltp_flower.models.registry import model_family
from fltp_flower.training import evaluate, make_optimizer, run_epoch

pytestmark = pytest.mark.slow


def test_short_training_beats_constant_velocity(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path))
    torch.set_num_threads(1)
    corpus = open_corpus("synthetic:tiny")
    meta = metadata(corpus)
    ids = meta[meta["split"] == "train"]["seq_id"].tolist()[:16]
    family = model_family("hivt-64")
    data = samples(corpus, family, ids, "train")
    baseline = constant_velocity_metrics(data)
    torch.manual_seed(0)
    model = family.build(dropout=0.1)
    optimizer = make_optimizer(model, lr=5e-3, weight_decay=1e-4)
    first, _ = run_epoch(family, model, optimizer, data, batch_size=16, seed=0)
    for step in range(1, 160):  # one step per epoch
        last, _ = run_epoch(family, model, optimizer, data, batch_size=16, seed=step)
    got = evaluate(family, model, data)
    assert last < first - 1.0
    assert got["minADE"] < baseline["minADE"], (got, baseline)
    assert got["minFDE"] < baseline["minFDE"], (got, baseline)
