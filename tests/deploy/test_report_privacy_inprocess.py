"""norm = "public" and report-epsilon through FLTPStrategy and the real ClientApp over an in-process Grid: what
leaves each client (no feature min/max; κ̄_c and the loss with exactly the seeded Laplace noise), what the server
uses (the public bounds) and the ε it charges each client (docs/threat-model.md §5)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from flwr.app import ArrayRecord
from support.grid_inprocess import InProcessGrid

from fltp_flower import protocol as P
from fltp_flower import report_privacy as RP
from fltp_flower.clientapp.app import app
from fltp_flower.clientapp.data import load_client_data
from fltp_flower.config import RunConfig
from fltp_flower.data.complexity import complexity
from fltp_flower.models.registry import model_family
from fltp_flower.recording.mcap_log import RoundLog, read_log
from fltp_flower.serverapp.run import build_selector
from fltp_flower.strategies.fltp import FLTPStrategy
from fltp_flower.training import selection_values

pytestmark = pytest.mark.slow  # synthetic:tiny once, registration and one FLTP-DR round of 3 clients
NUM = 3
RUN = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16, "strategy": "fltp-dr", "f1": 0.67, "nu": 1,
       "seed": 4, "norm": "public", "report-epsilon": 2.0, "loss-clip": 6.0}


@pytest.fixture(autouse=True)
def _isolated_data_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path_factory.getbasetemp() / "fltp-data"))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def _strategy(cfg: RunConfig, log: RoundLog) -> FLTPStrategy:
    return FLTPStrategy(build_selector(cfg, NUM), seed=cfg.seed, train_config={}, round_log=log, query_timeout=60,
                        wait_for_nodes_s=0, norm=cfg.norm,
                        report_noise=RP.report_noise(cfg.report_epsilon, cfg.loss_clip))


def test_public_norm_and_noisy_reports_leave_no_min_max_and_exactly_the_seeded_noise(tmp_path) -> None:
    cfg = RunConfig.from_flower(RUN)
    noise = RP.report_noise(cfg.report_epsilon, cfg.loss_clip)
    secret = 123456789  # node 2 keeps its noise seed to itself
    nodes = {n: {"partition-id": n, "num-partitions": NUM, **({RP.NOISE_SEED_KEY: secret} if n == 2 else {})}
             for n in range(NUM)}
    grid = InProcessGrid(app, nodes, RUN)
    family = model_family(cfg.model)
    torch.manual_seed(0)
    arrays = ArrayRecord(family.build(dropout=0.0).state_dict())
    with RoundLog(tmp_path / "rounds.mcap") as log:
        strategy = _strategy(cfg, log)
        strategy.start(grid, arrays, num_rounds=1)
    rec = read_log(tmp_path / "rounds.mcap")
    assert not rec["/fl/round/failures"]

    # describe: no raw min/max leaves any client; the server normalises with the public bounds and sends them
    describes = [r for r in grid.replies if r.metadata.message_type == P.DESCRIBE]
    assert len(describes) == NUM
    for reply in describes:
        assert set(reply.content["metrics"]) == {P.CLIENT_ID, P.NUM_EXAMPLES}
    assert strategy.norm == RP.PUBLIC_NORM
    sent = next(m for m in grid.sent if m.metadata.message_type == P.COMPLEXITY).content["config"]
    assert (list(sent[P.FEATURE_MIN]), list(sent[P.FEATURE_MAX])) == (RP.PUBLIC_NORM.fmin.tolist(),
                                                                      RP.PUBLIC_NORM.fmax.tolist())

    # κ̄_c: the public-bound κ of the client's scenes, clipped to [0, s], plus the Laplace draw of its seed
    asked = RP.query_bytes([(k, np.asarray(sent[k], np.float64).tobytes()) for k in (P.FEATURE_MIN, P.FEATURE_MAX,
                                                                                      P.SCALE)])
    logged_kappa = {c["id"]: c["kappa_mean"] for c in rec["/fl/clients"][0]["clients"]}
    data = {c: load_client_data(nodes[c], cfg) for c in range(NUM)}
    for c in range(NUM):
        clean = float(complexity(RP.public_features(data[c].features), RP.PUBLIC_NORM).mean())
        seed = secret if c == 2 else cfg.seed
        assert logged_kappa[c] == pytest.approx(RP.noisy_kappa(clean, noise, seed, c, asked), abs=1e-12)
        assert logged_kappa[c] != pytest.approx(clean, abs=1e-6)  # the noise is really there

    # the round-1 losses: clipped to [0, loss-clip] and noised, under the weights the client was sent
    values_msg = {m.metadata.dst_node_id: m for m in grid.sent if m.metadata.message_type == P.VALUES}
    logged_loss = {v["id"]: v["loss"] for m in rec["/fl/round/candidates"] for v in m["values"] if "loss" in v}
    model = family.build(dropout=0.0)
    model.load_state_dict(arrays.to_torch_state_dict())
    for c in range(NUM):
        clean = selection_values(family, model, data[c].samples, cfg.batch_size)["loss"]
        weights = RP.query_bytes((k, a.data) for k, a in values_msg[c].content["arrays"].items())
        expected = RP.noisy_loss(clean, noise, secret if c == 2 else cfg.seed, c, 1, weights)
        assert logged_loss[c] == pytest.approx(expected, rel=1e-5, abs=1e-5)

    # the ledger: one κ̄ report each in round 0, one loss report each in round 1 (DR asks all), ε = ε·reports
    privacy = {m["round"]: m for m in rec["/fl/round/report-privacy"]}
    assert sorted(privacy) == [0, 1]
    assert [c["epsilon"] for c in privacy[0]["clients"]] == [2.0] * NUM and privacy[0]["epsilon_total"] == 2.0
    assert privacy[1]["loss_reports_now"] == [0, 1, 2] and privacy[1]["epsilon_total"] == pytest.approx(4.0)
    assert privacy[1]["norm"] == "public" and privacy[1]["loss_range"] == [0.0, 6.0]
    # the decision used the noisy values it logged
    rules = {x["id"]: x["rule"] for x in rec["/fl/round/selection"][0]["rules"]}
    top = max(logged_kappa, key=lambda c: (logged_kappa[c], -c))
    rest = max((c for c in range(NUM) if c != top), key=lambda c: (logged_loss[c], -c))
    assert rules == {top: "top-complexity", rest: "top-loss"}
