"""`fltp evaluate` on a checkpoint that is not a readable fltp checkpoint: exit 2 with one line naming the file
and the problem, before any data is touched."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from support.cli import failing_cli

from fltp_flower.models.registry import model_family


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """A real checkpoint in the layout `train-central` writes (model name + weights)."""
    path = tmp_path_factory.mktemp("ckpt") / "best.pt"
    family = model_family("hivt-64")
    torch.save({"model_name": family.name, "model": family.build(dropout=0.0).state_dict()}, path)
    return path


def _bad(kind: str, folder: Path, good: Path) -> Path:
    path = folder / f"{kind}.pt"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        path.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    elif kind == "random-bytes":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "wrong-kind":
        torch.save({"weights": [1, 2, 3]}, path)
    elif kind == "wrong-model":
        state = torch.load(good, weights_only=False)
        torch.save({"model_name": "hivt-128", "model": state["model"]}, path)
    return path


PROBLEM = {
    "missing": "no such checkpoint file",
    "empty": "empty file",
    "truncated": "not a readable checkpoint",
    "random-bytes": "not a readable checkpoint",
    "wrong-kind": "not an fltp checkpoint",
    "wrong-model": "weights do not fit hivt-128",
}


@pytest.mark.parametrize("kind", sorted(PROBLEM))
def test_evaluate_refuses_a_bad_checkpoint_in_one_line(kind, good, tmp_path, monkeypatch, capsys):
    bad = _bad(kind, tmp_path, good)
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "home"))
    code, err = failing_cli(["evaluate", str(bad), "--data", "synthetic:tiny"], monkeypatch, capsys)
    assert code == 2
    assert len(err) == 1 and str(bad) in err[0] and PROBLEM[kind] in err[0], err
    assert not (tmp_path / "home").exists()  # refused before any data was generated or read


def test_a_good_checkpoint_loads(good):
    from fltp_flower.central import load_checkpoint

    family, model = load_checkpoint(good, model_family)
    assert family.name == "hivt-64" and sum(p.numel() for p in model.parameters()) == 653_369


@pytest.mark.parametrize("kind", ["empty", "truncated", "random-bytes", "wrong-kind"])
def test_resume_refuses_a_corrupt_run_checkpoint_before_any_round(kind, tmp_path):
    """The ServerApp's resume check (called before it waits for clients) names checkpoint.pt and the problem."""
    import json

    from fltp_flower.serverapp.app import resume_checkpoint

    run = tmp_path / "run"
    run.mkdir()
    config = {"strategy": "fltp-dr", "seed": 0}
    (run / "config.json").write_text(json.dumps({"run-config": config}))
    good = tmp_path / "good.pt"
    torch.save({"round": 2, "arrays": {}, "strategy": {}, "best_minFDE": 3.0}, good)
    assert resume_checkpoint(run, config)[1] is not None  # no checkpoint.pt yet
    _bad(kind, tmp_path, good).rename(run / "checkpoint.pt")
    checkpoint, problem = resume_checkpoint(run, config)
    assert checkpoint is None and str(run / "checkpoint.pt") in problem
    good.rename(run / "checkpoint.pt")
    checkpoint, problem = resume_checkpoint(run, config)
    assert problem is None and checkpoint["round"] == 2


INIT_PROBLEM = {**PROBLEM, "wrong-kind": "not an fltp checkpoint", "wrong-model": "a hivt-128 checkpoint, but the "
                "run's model is hivt-64"}


@pytest.mark.parametrize("kind", sorted(INIT_PROBLEM))
def test_init_refuses_a_bad_checkpoint_in_one_line(kind, good, tmp_path):
    """The ServerApp's `init` check (before it writes or waits for anything) names the file and the problem."""
    from fltp_flower.data.errors import DataError
    from fltp_flower.pretrained import load_init

    bad = _bad(kind, tmp_path, good)
    with pytest.raises(DataError) as caught:
        load_init(str(bad), "hivt-64")
    message = str(caught.value)
    assert "\n" not in message and str(bad) in message and INIT_PROBLEM[kind] in message, message


def test_init_refuses_an_unknown_builtin():
    from fltp_flower.data.errors import DataError
    from fltp_flower.pretrained import load_init

    with pytest.raises(DataError, match="builtin:hpnet: no such builtin checkpoint; builtin ones: builtin:hivt-64"):
        load_init("builtin:hpnet", "hpnet")


def test_init_of_another_model_is_refused():
    """The shipped HiVT-64 for a run of HiVT-128."""
    from fltp_flower.data.errors import DataError
    from fltp_flower.pretrained import load_init

    with pytest.raises(DataError, match="a hivt-64 checkpoint, but the run's model is hivt-128"):
        load_init("builtin:hivt-64", "hivt-128")


def test_a_run_from_before_a_new_key_resumes_when_the_key_keeps_its_default(tmp_path: Path) -> None:
    """A config.json written before a run-config key existed (e.g. `loss-sample`) is compared with that key's
    default: resumable when the key is left at it, refused when it is set otherwise."""
    import json

    from fltp_flower.serverapp.app import resume_problem

    (tmp_path / "checkpoint.pt").write_bytes(b"x")
    (tmp_path / "config.json").write_text(json.dumps({"run-config": {"strategy": "fltp-dr", "seed": 1}}))
    assert resume_problem(tmp_path, {"strategy": "fltp-dr", "seed": 1, "loss-sample": 0}) is None
    assert "['loss-sample']" in resume_problem(tmp_path, {"strategy": "fltp-dr", "seed": 1, "loss-sample": 8})
    assert "['seed']" in resume_problem(tmp_path, {"strategy": "fltp-dr", "seed": 2, "loss-sample": 0})
