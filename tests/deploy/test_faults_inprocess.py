"""FLTPStrategy against the real ClientApp over an in-process Grid, with faulty nodes: every bad reply is
rejected and recorded on /fl/round/failures, never aggregated, and the global model stays finite."""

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
from fltp_flower.strategies.aggregate import RunningFedAvg
from fltp_flower.strategies.fltp import FLTPStrategy

pytestmark = pytest.mark.slow  # ~15 s idle, ~50 s on a loaded 2-core box (data generation + 14 local trainings)
RUN_CONFIG = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16, "strategy": "fltp", "f1": 1.0}
GOOD = (0, 1)
# node id -> (node config, the word each round's failure reason must contain)
FAULTY = {
    2: ({"fault": "raise,nan-loss", "fault-rounds": "1,2"}, {1: "injected fault", 2: "non-finite training loss"}),
    3: ({"fault": "nan-weights,inf-weights", "fault-rounds": "1,2"}, {1: "non-finite", 2: "non-finite"}),
    4: ({"fault": "missing-keys,extra-keys", "fault-rounds": "1,2"}, {1: "missing", 2: "extra"}),
    5: ({"fault": "bad-shape,bad-dtype", "fault-rounds": "1,2"}, {1: "shape", 2: "not floating"}),
    6: ({"fault": "huge-update"}, {1: "exceeds the bound", 2: "exceeds the bound"}),
}
NUM_PARTITIONS = 7
MAX_NORM = 1e3  # a real one-epoch update moves the weights by far less; huge-update by far more


@pytest.fixture(autouse=True)
def _isolated_data_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path_factory.getbasetemp() / "fltp-data"))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def _node_configs(tmp_path) -> dict[int, dict]:
    nodes = {n: {"partition-id": n, "num-partitions": NUM_PARTITIONS} for n in (*GOOD, *FAULTY)}
    for n, (cfg, _) in FAULTY.items():
        nodes[n].update(cfg)
    bad = tmp_path / "bad" / "train" / "data"
    bad.mkdir(parents=True)
    (bad / "1.csv").write_text("not,an,argoverse\nfile,at,all\n")
    nodes[90] = {"data-dir": str(tmp_path / "missing"), "client-id": 90}
    nodes[91] = {"data-dir": str(tmp_path / "bad"), "client-id": 91}
    return nodes


def test_faulty_updates_are_rejected_recorded_and_never_aggregated(tmp_path, monkeypatch) -> None:
    cfg = RunConfig.from_flower(RUN_CONFIG)
    grid = InProcessGrid(app, _node_configs(tmp_path), RUN_CONFIG)
    family = model_family(cfg.model)
    start = ArrayRecord(family.build(dropout=cfg.dropout).state_dict())
    folded: dict[int, int] = {}  # updates folded into each round's running FedAvg (one instance a round)
    real_add = RunningFedAvg.add

    def spy(self, flat, weight):  # which updates reach FedAvg (each a flat float vector)
        folded[id(self)] = folded.get(id(self), 0) + 1
        assert np.all(np.isfinite(flat))
        return real_add(self, flat, weight)

    monkeypatch.setattr(RunningFedAvg, "add", spy)
    with RoundLog(tmp_path / "rounds.mcap") as log:
        strategy = FLTPStrategy(build_selector(cfg, NUM_PARTITIONS), seed=0, train_config={}, round_log=log,
                                query_timeout=60, max_update_norm=MAX_NORM)
        result = strategy.start(grid, start, num_rounds=2)
    rec = read_log(tmp_path / "rounds.mcap")

    # the two nodes with bad data directories never registered; their clear error is recorded
    describe = [f for m in rec["/fl/round/failures"] if m["phase"] == "describe" for f in m["failures"]]
    by_node = {f["id"]: f["reason"] for f in describe}
    assert set(by_node) == {90, 91}
    assert "missing" in by_node[90] and "train/data" in by_node[90]
    assert str(tmp_path / "bad") in by_node[91]
    assert sorted(c["id"] for c in rec["/fl/clients"][0]["clients"]) == [*GOOD, *FAULTY]

    train = {m["round"]: m for m in rec["/fl/round/train"]}
    failures = {m["round"]: {f["id"]: f["reason"] for f in m["failures"]}
                for m in rec["/fl/round/failures"] if m["phase"] == "train"}
    for r in (1, 2):
        assert sorted(c["id"] for c in train[r]["clients"]) == list(GOOD)  # only good updates count
        assert set(failures[r]) == set(FAULTY)
        for cid, (_, reasons) in FAULTY.items():
            assert reasons[r] in failures[r][cid], (r, cid, failures[r][cid])
    assert list(folded.values()) == [len(GOOD), len(GOOD)]
    final = result.arrays.to_torch_state_dict()
    assert set(final) == set(start.to_torch_state_dict())
    assert all(torch.isfinite(v).all() for v in final.values() if v.is_floating_point())
    assert not all(torch.equal(final[k], v) for k, v in start.to_torch_state_dict().items())
