"""`fltp viz record`: a trained model's recording on validation scenes of chosen strata, its modes equal to the
model's own predictions, and clear errors for weights that name no model or do not fit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fltp_flower.data.errors import DataError
from fltp_flower.pretrained import builtin_path
from fltp_flower.recording.rerun_blueprint import metric_path, scene_path
from viz.load import read_rrd
from viz.record import load_weights, record_model

DATA = "synthetic:tiny"


def test_recording_of_a_plain_state_dict_holds_its_modes_on_scenes_of_the_chosen_stratum(tmp_path: Path) -> None:
    from fltp_flower.corpus import central_data, validation_samples

    weights = tmp_path / "final_model.pt"  # what a run (or `--keep-models`) leaves: a bare state dict
    torch.save(torch.load(builtin_path("hivt-64"), weights_only=False)["model"], weights)
    path = record_model(weights, tmp_path / "rec", model="hivt-64", data=DATA, val_size=18, seed=0, manifest=None,
                        count=2, strata=["H"], label=16)
    rows = read_rrd(path)
    family, net = load_weights(weights, "hivt-64")
    corpus, _, ids, strata = central_data(DATA, None, None, 18, 0)
    val, kept = validation_samples(corpus, family, ids, strata)
    hard = {str(s["seq_id"]): s for s, st in zip(val, kept, strict=True) if st == "H"}
    shown = [p.split("/")[2] for p in rows if p.endswith("/pred/modes")]
    assert len(shown) == 2 and set(shown) <= set(hard)  # two Hard scenes, nothing else
    net.eval()
    with torch.no_grad():
        pred = family.predict_target(net, family.collate([hard[s] for s in shown]))
    for b, seq in enumerate(shown):
        (modes,) = rows[f"{scene_path(seq)}/pred/modes"]
        assert modes["round"] == 16
        np.testing.assert_allclose(modes["probability"], pred.prob[b].numpy(), rtol=1e-5)
    (ade,) = [r for r in rows[metric_path("minADE")] if r["round"] is not None]
    (cv,) = [r for r in rows[metric_path("cv/minADE")] if r["round"] is not None]
    assert ade["round"] == 16 and ade["Scalars:scalars"][0] != cv["Scalars:scalars"][0]
    named = record_model(weights, tmp_path / "named", model="hivt-64", data=DATA, val_size=18, seed=0,
                         manifest=None, count=6, strata=["E"], scenes=shown[::-1])  # named scenes, not a draw
    assert [p.split("/")[2] for p in read_rrd(named) if p.endswith("/pred/modes")] == shown[::-1]
    with pytest.raises(DataError, match="not in this validation set"):
        record_model(weights, tmp_path / "bad", model="hivt-64", data=DATA, val_size=18, seed=0, manifest=None,
                     count=1, strata=["E"], scenes=["no-such-scene"])


def test_weights_that_name_no_model_or_do_not_fit_are_refused_with_the_file(tmp_path: Path) -> None:
    bare = tmp_path / "final_model.pt"
    torch.save({"w": torch.zeros(2)}, bare)
    with pytest.raises(DataError, match="--model") as err:
        load_weights(bare, None)
    assert str(bare) in str(err.value)
    with pytest.raises(DataError, match="do not fit hivt-64"):
        load_weights(bare, "hivt-64")
