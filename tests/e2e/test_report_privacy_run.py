"""`flwr run .` on the simulation engine with norm = "public" and report-epsilon: the round log read back shows
the public constants at work (κ̄_c = the seeded noisy report of the public-bound κ), the ε each client spent,
and a selection taken on the noisy values it records."""

from __future__ import annotations

import numpy as np
import pytest

from fltp_flower import protocol as P
from fltp_flower import report_privacy as RP
from fltp_flower.clientapp.data import load_client_data
from fltp_flower.config import RunConfig
from fltp_flower.data.complexity import complexity
from fltp_flower.recording.mcap_log import read_log

pytestmark = pytest.mark.slow
NODES = 3
EPS = 0.5
CONFIG = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16, "num-server-rounds": 1, "strategy": "fltp-dr",
          "f1": 0.67, "nu": 1, "seed": 6, "norm": "public", "report-epsilon": EPS, "loss-clip": 8.0}


def test_a_public_norm_noisy_run_records_its_privacy_spend(flower, monkeypatch) -> None:
    out, _ = flower.run(NODES, **CONFIG)
    log = read_log(out / "rounds.mcap")
    assert "__torn__" not in log and not log["/fl/round/failures"]
    assert log["/fl/run"][0]["config"]["norm"] == "public"

    # κ̄_c is what each client computed under the public bounds, plus its seeded noise (the run seed: no secret)
    monkeypatch.setenv("FLTP_DATA_HOME", flower.env["FLTP_DATA_HOME"])
    cfg = RunConfig.from_flower(CONFIG)
    noise = RP.report_noise(cfg.report_epsilon, cfg.loss_clip)
    asked = RP.query_bytes([(P.FEATURE_MIN, RP.PUBLIC_NORM.fmin.tobytes()), (P.FEATURE_MAX, RP.PUBLIC_NORM.fmax.tobytes()),
                            (P.SCALE, np.float64(RP.PUBLIC_NORM.s).tobytes())])
    kappa = {c["id"]: c["kappa_mean"] for c in log["/fl/clients"][0]["clients"]}
    assert sorted(kappa) == list(range(NODES))
    for c in range(NODES):
        features = load_client_data({"partition-id": c, "num-partitions": NODES}, cfg).features
        clean = float(complexity(RP.public_features(features), RP.PUBLIC_NORM).mean())
        assert kappa[c] == pytest.approx(RP.noisy_kappa(clean, noise, cfg.seed, c, asked), abs=1e-12)

    # ε by basic composition: one κ̄ report (round 0), then one loss report per client in round 1
    privacy = {m["round"]: m for m in log["/fl/round/report-privacy"]}
    assert sorted(privacy) == [0, 1]
    assert privacy[0]["epsilon_total"] == pytest.approx(EPS) and privacy[0]["loss_reports_now"] == []
    assert privacy[1]["loss_reports_now"] == list(range(NODES))
    assert {c["id"]: c["epsilon"] for c in privacy[1]["clients"]} == pytest.approx({c: 2 * EPS for c in range(NODES)})
    assert privacy[1]["epsilon_total"] == pytest.approx(2 * EPS)
    assert privacy[1]["loss_range"] == [0.0, 8.0] and privacy[1]["kappa_range"] == [0.0, 9.0]

    # the selection is the DR rule on the logged (noisy) values
    loss = {v["id"]: v["loss"] for v in log["/fl/round/candidates"][0]["values"] if "loss" in v}
    assert sorted(loss) == list(range(NODES))
    top = max(kappa, key=lambda c: (kappa[c], -c))
    rest = max((c for c in loss if c != top), key=lambda c: (loss[c], -c))
    rules = {x["id"]: x["rule"] for x in log["/fl/round/selection"][0]["rules"]}
    assert rules == {top: "top-complexity", rest: "top-loss"}
