"""What a new user sees (`make run`, here shorter): a run from the shipped pretrained model with several clients
selected per round by different rules, constant velocity recorded in the round-0 evaluation and printed beside
the model in the end-of-run summary, a quiet console; a bad `init` (or `node-ids` in simulation) refused in one
line before any round."""

from __future__ import annotations

import math
import re
import subprocess

import numpy as np
import pytest
import torch

from fltp_flower.config import RunConfig
from fltp_flower.evaluation import constant_velocity_metrics
from fltp_flower.pretrained import load_init
from fltp_flower.recording.mcap_log import read_log
from fltp_flower.serverapp.run import RunState, evaluation_set
from fltp_flower.training import evaluate

pytestmark = pytest.mark.slow
NODES = 6
CONFIG = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16, "num-server-rounds": 2, "strategy": "fltp-dr",
          "f1": 0.5, "nu": 1, "seed": 2, "init": "builtin:hivt-64"}
UNACTIONABLE = ("FutureWarning", "RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "fraction_evaluate",
                "Manually terminating")
ROW = re.compile(r"^\s+(\d+)" + r"\s+([\d.]+)" * 6 + r"\s+(.+)$")


def _server_side(flower, monkeypatch) -> tuple[RunState, tuple[list[dict], list[str]]]:
    """The run's validation set, rebuilt here from its config and data home (the manifest it wrote)."""
    monkeypatch.setenv("FLTP_DATA_HOME", flower.env["FLTP_DATA_HOME"])
    cfg = RunConfig.from_flower(CONFIG)
    state = RunState.create(cfg, NODES)
    return state, evaluation_set(state)


def test_pretrained_run_prints_the_method_beside_constant_velocity(flower, monkeypatch) -> None:
    out, text = flower.run(NODES, **CONFIG)
    log = read_log(out / "rounds.mcap")
    assert not log["/fl/round/failures"]
    for word in UNACTIONABLE:
        assert word not in text, f"{word!r} in the console:\n{text[-3000:]}"
    assert "[ROUND 1/2]" in text and "[ROUND 2/2]" in text  # Flower's round lines stay

    # constant velocity, once, in the round-0 evaluation message (overall and per stratum)
    evals = {m["round"]: m["metrics"] for m in log["/fl/round/eval"]}
    cv_keys = {k for k in evals[0] if k.startswith("cv/")}
    assert {"cv/minADE", "cv/minFDE", "cv/MR"} | {f"cv/{m}/{s}" for m in ("minADE", "minFDE", "MR")
                                                  for s in "EMH"} == cv_keys
    assert not any(k.startswith("cv/") for r in (1, 2) for k in evals[r])

    # init: round 0 is the shipped checkpoint's evaluation, far better than the seeded random start and than CV
    state, val = _server_side(flower, monkeypatch)
    model = state.family.build(dropout=0.0)
    model.load_state_dict(load_init(CONFIG["init"], "hivt-64"))
    expected = evaluate(state.family, model, val[0], CONFIG["batch-size"], val[1])
    for key in ("minADE", "minFDE", "MR", "NLL", "minADE/H"):
        assert evals[0][key] == pytest.approx(expected[key], rel=1e-4, abs=1e-6), key
    cv = constant_velocity_metrics(*val)
    assert evals[0]["cv/minADE"] == pytest.approx(cv["minADE"], rel=1e-6)
    torch.manual_seed(CONFIG["seed"])
    random_start = evaluate(state.family, state.family.build(dropout=0.0), val[0], CONFIG["batch-size"], val[1])
    assert evals[0]["minADE"] < 0.5 * random_start["minADE"]
    assert evals[0]["minADE"] < evals[0]["cv/minADE"]

    # several clients per round, chosen by complexity and by loss
    selection = {m["round"]: m for m in log["/fl/round/selection"]}
    for r in (1, 2):
        rules = [x["rule"] for x in selection[r]["rules"]]
        assert len(rules) == 3 and rules.count("top-complexity") == 1 and rules.count("top-loss") == 2

    # the summary: per round the model beside CV, who was selected by which rule, the commands
    lines = text.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("[fltp] summary:"))
    assert f"{NODES} clients" in lines[head] and "constant velocity (CV)" in lines[head]
    rows = {int(m.group(1)): m for line in lines[head + 2: head + 5] if (m := ROW.match(line))}
    assert sorted(rows) == [0, 1, 2]
    for r, row in rows.items():
        model_cells = [float(row.group(i)) for i in (2, 3, 4)]
        cv_cells = [float(row.group(i)) for i in (5, 6, 7)]
        assert np.allclose(model_cells, [evals[r][k] for k in ("minADE", "minFDE", "MR")], atol=5e-4)
        assert np.allclose(cv_cells, [evals[0][f"cv/{k}"] for k in ("minADE", "minFDE", "MR")], atol=5e-4)
    assert rows[0].group(8) == "start: builtin:hivt-64"
    for r in (1, 2):
        assert rows[r].group(8) == ", ".join(f"{x['id']} {x['rule']}" for x in selection[r]["rules"])
    assert any(line.startswith("[fltp] after round 2 the model beats constant velocity") for line in lines)
    assert f"[fltp] open the recording: fltp viz open {out}" in lines
    assert any(line.startswith(f"[fltp] plot the curves:    fltp viz curves {out} -o") for line in lines)
    assert all(math.isfinite(v) for v in evals[2].values())


def test_a_bad_init_file_is_refused_in_one_line_before_any_round(flower, tmp_path) -> None:
    bad = tmp_path / "model.pt"
    bad.write_bytes(np.random.default_rng(0).bytes(4096))
    before = set(flower.runs_home.glob("*")) if flower.runs_home.exists() else set()
    proc = subprocess.run(flower.command(2, **{**CONFIG, "init": str(bad)}), env=flower.env, capture_output=True,
                          text=True, timeout=600, check=False)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text[-3000:]
    refusals = [line for line in text.splitlines() if "[fltp]" in line]
    assert len(refusals) == 1, text[-3000:]
    assert refusals[0].startswith(f"[fltp] cannot start from init: {bad}: not a readable checkpoint"), refusals
    assert "[ROUND" not in text
    after = set(flower.runs_home.glob("*")) if flower.runs_home.exists() else set()
    assert after == before  # nothing written


def test_a_mixture_size_without_a_mixture_is_refused_in_one_line_before_anything_is_written(flower) -> None:
    before = set(flower.runs_home.glob("*")) if flower.runs_home.exists() else set()
    proc = subprocess.run(flower.command(2, **{**CONFIG, "mixture-size": 40}), env=flower.env, capture_output=True,
                          text=True, timeout=600, check=False)
    text = proc.stdout + proc.stderr
    refusals = [line for line in text.splitlines() if "[fltp]" in line]
    assert len(refusals) == 1 and refusals[0].startswith("[fltp] cannot start: run-config mixture-size"), text[-3000:]
    assert "[ROUND" not in text
    after = set(flower.runs_home.glob("*")) if flower.runs_home.exists() else set()
    assert after == before  # nothing written


EARLY = {**CONFIG, "init": "builtin:hivt-64-early", "lr": 0.003, "local-epochs": 3}  # `make run`'s start


def test_the_first_run_from_the_early_checkpoint_improves_the_model(flower) -> None:
    """`make run` starts from `builtin:hivt-64-early` with 3 local epochs at lr 3e-3: the rounds must visibly
    improve the global model, and the summary says so (and why a rule repeats a client)."""
    out, text = flower.run(NODES, **EARLY)
    evals = {m["round"]: m["metrics"] for m in read_log(out / "rounds.mcap")["/fl/round/eval"]}
    assert evals[2]["minADE"] < evals[1]["minADE"] < evals[0]["minADE"]
    lines = text.splitlines()
    progress = next(line for line in lines if line.startswith("[fltp] over rounds 1-2 the global model"))
    assert progress.startswith("[fltp] over rounds 1-2 the global model improved: minADE ")
    assert f"{evals[0]['minADE']:.3f} -> {evals[2]['minADE']:.3f} m" in progress
