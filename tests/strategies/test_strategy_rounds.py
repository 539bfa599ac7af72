"""Every registered strategy driven through FLTPStrategy and the real ClientApp (in-process Grid, real HiVT-64
on the built-in city): the round log must show exactly what the pure selector decides from the logged values,
and the query phase must ask exactly who the selector needs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from flwr.app import ArrayRecord
from support.grid_inprocess import InProcessGrid

from fltp_flower.clientapp.app import app
from fltp_flower.config import RunConfig
from fltp_flower.models.registry import model_family
from fltp_flower.recording.mcap_log import RoundLog, read_log
from fltp_flower.serverapp.run import build_selector
from fltp_flower.strategies.fltp import FLTPStrategy

pytestmark = pytest.mark.slow  # ~10-20 s per strategy on 2 cores
NODES = 4
STRATEGIES = ["fltp", "fltp-nll", "fltp-au", "fltp-dr", "fltp-dr-prob", "high-loss", "high-rank-random",
              "power-of-choice", "oort"]
QUERIED = {  # round -> how many clients the query phase asks (k1 = 2, k2 = d = 3 of C = 4)
    "fltp": (0, 0), "fltp-nll": (0, 3), "fltp-au": (0, 3), "fltp-dr": (4, 4), "fltp-dr-prob": (4, 4),
    "high-loss": (4, 4), "high-rank-random": (0, 0), "power-of-choice": (3, 3), "oort": (0, 0),
}


@pytest.fixture(autouse=True)
def _data_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path_factory.getbasetemp() / "fltp-data"))


def _values(row: dict) -> dict[str, float]:
    return {k: v for k, v in row.items() if k != "id"}


@pytest.mark.parametrize("name", STRATEGIES)
def test_strategy_round_log_matches_its_selector(name: str, tmp_path) -> None:
    run_config = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16, "strategy": name, "f1": 0.5,
                  "f2": 0.75, "nu": 1, "seed": 3}
    cfg = RunConfig.from_flower(run_config)
    grid = InProcessGrid(app, {n: {"partition-id": n, "num-partitions": NODES} for n in range(NODES)}, run_config)
    start = ArrayRecord(model_family(cfg.model).build(dropout=cfg.dropout).state_dict())
    with RoundLog(tmp_path / "rounds.mcap") as log:
        FLTPStrategy(build_selector(cfg, NODES), seed=cfg.seed, train_config={}, round_log=log).start(
            grid, start, num_rounds=2)
    rec = read_log(tmp_path / "rounds.mcap")
    assert not rec["/fl/round/failures"]
    replay, rng = build_selector(cfg, NODES), np.random.default_rng(cfg.seed)  # the same policy, same seed
    for r in (1, 2):
        cand = next(m for m in rec["/fl/round/candidates"] if m["round"] == r)
        sel = next(m for m in rec["/fl/round/selection"] if m["round"] == r)
        train = next(m for m in rec["/fl/round/train"] if m["round"] == r)
        assert len(cand["queried"]) == QUERIED[name][r - 1]
        values: dict[str, dict[int, float]] = {}
        for row in cand["values"]:
            for key, v in _values(row).items():
                values.setdefault(key, {})[row["id"]] = v
        static = {k: v for k, v in values.items() if k in ("kappa", "num-examples")}
        query = replay.query(cand["pool"], static, r, rng)
        assert sorted(query.clients if query else ()) == cand["queried"]
        expected = replay.select(cand["pool"], values, r, rng)
        assert sel["selected"] == list(expected.clients)
        assert {x["id"]: x["rule"] for x in sel["rules"]} == expected.rule
        assert len(set(sel["selected"])) == 2 and set(sel["selected"]) <= set(cand["pool"])
        assert sorted(c["id"] for c in train["clients"]) == sorted(sel["selected"])
        replay.observe(r, {"loss": {c["id"]: c["loss"] for c in train["clients"]},
                           "num-examples": {c["id"]: float(c["num_examples"]) for c in train["clients"]}})


def _round1_losses(run_config: dict, tmp_path, name: str) -> dict[int, float]:
    cfg = RunConfig.from_flower(run_config)
    grid = InProcessGrid(app, {n: {"partition-id": n, "num-partitions": NODES} for n in range(NODES)}, run_config)
    torch.manual_seed(cfg.seed)  # the same start model for every call, whatever ran before
    start = ArrayRecord(model_family(cfg.model).build(dropout=cfg.dropout).state_dict())
    with RoundLog(tmp_path / f"{name}.mcap") as log:
        FLTPStrategy(build_selector(cfg, NODES), seed=cfg.seed, train_config={}, round_log=log).start(
            grid, start, num_rounds=1)
    cand = next(m for m in read_log(tmp_path / f"{name}.mcap")["/fl/round/candidates"] if m["round"] == 1)
    return {row["id"]: row["loss"] for row in cand["values"] if "loss" in row}


def test_loss_sample_queries_a_fixed_sample_of_each_clients_scenes(tmp_path) -> None:
    """`loss-sample`: FLTP-DR's reported losses come from a seeded sample of each client's scenes: the same
    sample on a second run, other values than over all scenes."""
    base = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16, "strategy": "fltp-dr", "f1": 0.5,
            "nu": 1, "seed": 3}
    full = _round1_losses(base, tmp_path, "full")
    sampled = _round1_losses({**base, "loss-sample": 3}, tmp_path, "sampled")
    again = _round1_losses({**base, "loss-sample": 3}, tmp_path, "again")
    assert sorted(full) == sorted(sampled) == list(range(NODES))
    assert sampled == again
    assert all(sampled[c] != full[c] for c in full)  # every tiny client holds more than 3 scenes
