"""`flwr run .` end to end on the built-in synthetic city: the MCAP round log must show exactly what the
selectors decide, given the values the clients reported."""

from __future__ import annotations

import math

import pytest
import torch

from fltp_flower.models.hivt import HiVT
from fltp_flower.recording.mcap_log import read_log, read_metadata
from viz.load import read_rrd

pytestmark = pytest.mark.slow
COMMON = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16, "num-server-rounds": 2}


def _by_round(log: dict, topic: str) -> dict[int, dict]:
    return {m["round"]: m for m in log[topic]}


def test_fltp_dr_selects_by_complexity_then_loss(flower) -> None:
    out, text = flower.run(3, strategy="fltp-dr", f1=0.67, nu=1, **COMMON)
    assert "outputs in" in text
    log = read_log(out / "rounds.mcap")
    assert "__torn__" not in log
    assert read_metadata(out / "rounds.mcap")["strategy"] == "fltp-dr"
    clients = {c["id"]: c for c in log["/fl/clients"][0]["clients"]}
    assert sorted(clients) == [0, 1, 2]
    assert all(c["num_examples"] > 0 and math.isfinite(c["kappa_mean"]) for c in clients.values())
    top_kappa = max(clients, key=lambda c: (clients[c]["kappa_mean"], -c))
    candidates, selection = _by_round(log, "/fl/round/candidates"), _by_round(log, "/fl/round/selection")
    train = _by_round(log, "/fl/round/train")
    # each round ends with its phase times; the server's share is small next to the clients' exchanges
    timing = _by_round(log, "/fl/round/timing")
    assert sorted(timing) == [0, 1, 2]
    for r in (1, 2):
        t = timing[r]
        assert all(t[k] >= 0 for k in ("query_s", "select_s", "train_s", "aggregate_s", "eval_s", "checkpoint_s", "log_s"))
        assert t["train_s"] > t["select_s"] and t["query_s"] > 0
    for r in (1, 2):
        rules = {x["id"]: x["rule"] for x in selection[r]["rules"]}
        assert len(rules) == 2 and rules[top_kappa] == "top-complexity"
        loss = {v["id"]: v["loss"] for v in candidates[r]["values"] if "loss" in v}
        assert sorted(loss) == [0, 1, 2]  # DR asks every client for its loss each round
        rest = max((c for c in loss if c != top_kappa), key=lambda c: (loss[c], -c))
        assert rules[rest] == "top-loss"
        assert sorted(x["id"] for x in train[r]["clients"]) == sorted(rules)
        assert all(x["num_examples"] == clients[x["id"]]["num_examples"] for x in train[r]["clients"])
    evals = _by_round(log, "/fl/round/eval")
    assert sorted(evals) == [0, 1, 2]
    for m in evals.values():
        assert all(math.isfinite(m["metrics"][k]) for k in ("minADE", "minFDE", "MR", "NLL", "brierMinFDE"))
        assert {"minADE/E", "minADE/M", "minADE/H"} <= set(m["metrics"])
    assert not log["/fl/round/failures"]
    final = torch.load(out / "final_model.pt")
    model = HiVT.from_preset("hivt-64")
    model.load_state_dict(final)  # the aggregated global model is a valid HiVT-64
    assert not all(torch.equal(a, b) for a, b in zip(final.values(), HiVT.from_preset("hivt-64").state_dict().values()))
    assert (out / "best_model.pt").exists() and (out / "checkpoint.pt").exists()
    rrd = read_rrd(out / "recording.rrd")  # the run's Rerun recording: metrics at every evaluated round
    minade = [(row["round"], row) for row in rrd["/metrics/val/minADE"] if row["round"] is not None]
    assert sorted(r for r, _ in minade) == [0, 1, 2]
    scalars = {r: next(v for k, v in row.items() if k.endswith("scalars")) for r, row in minade}
    for r in (0, 1, 2):
        assert float(scalars[r][0]) == pytest.approx(evals[r]["metrics"]["minADE"], rel=1e-6)
    assert any(path.startswith("/scenes/") for path in rrd)


def test_fltp_nll_queries_a_pool_and_takes_the_top_nll(flower) -> None:
    out, _ = flower.run(3, strategy="fltp-nll", f1=0.34, f2=0.67, **COMMON)
    log = read_log(out / "rounds.mcap")
    candidates, selection = _by_round(log, "/fl/round/candidates"), _by_round(log, "/fl/round/selection")
    assert candidates[1]["queried"] == []  # round 1: uniform, no values yet
    assert [x["rule"] for x in selection[1]["rules"]] == ["uniform"]
    queried = candidates[2]["queried"]
    assert len(queried) == 2
    nll = {v["id"]: v["nll"] for v in candidates[2]["values"] if "nll" in v}
    assert sorted(nll) == sorted(queried)
    best = max(nll, key=lambda c: (nll[c], -c))
    assert selection[2]["selected"] == [best] and selection[2]["rules"][0]["rule"] == "top-nll"


def test_hpnet_clients_train_and_answer_the_loss_query(flower) -> None:
    """The HPNet family through the whole app: FLTP-DR's loss query, local training, FedAvg, evaluation."""
    from fltp_flower.models.hpnet.model import HPNet

    out, _ = flower.run(4, strategy="fltp-dr", f1=0.5, nu=1, model="hpnet-small", data="synthetic:tiny",
                        **{"val-size": 9, "batch-size": 4, "num-server-rounds": 1, "record-scenes": 1})
    log = read_log(out / "rounds.mcap")
    assert not log["/fl/round/failures"], log["/fl/round/failures"]
    loss = {v["id"]: v["loss"] for v in _by_round(log, "/fl/round/candidates")[1]["values"] if "loss" in v}
    assert sorted(loss) == [0, 1, 2, 3] and all(math.isfinite(v) for v in loss.values())
    assert len(_by_round(log, "/fl/round/train")[1]["clients"]) == 2
    evals = _by_round(log, "/fl/round/eval")
    assert sorted(evals) == [0, 1] and all(math.isfinite(evals[r]["metrics"]["minFDE"]) for r in (0, 1))
    HPNet.from_preset("hpnet-small").load_state_dict(torch.load(out / "final_model.pt"))
