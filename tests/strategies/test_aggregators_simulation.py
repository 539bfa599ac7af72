"""FLTP-DR over each of Flower's aggregators and DP wrappers, and a sign-flipping vehicle against FedAvg and two
robust aggregators, end to end through Flower's simulation engine: the app's real ServerApp `main` (once per
configuration, in one simulation) and its real ClientApp handlers on the tiny built-in city. The same seed gives
the same initial model, the same round-1 selection and the same local updates in every configuration, so the
aggregates can be compared with each other."""

from __future__ import annotations

import contextlib
import io
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from flwr.app import Context, RecordDict
from flwr.serverapp import Grid, ServerApp
from support import tiny_client_app

from fltp_flower import protocol as P
from fltp_flower import report_privacy as RP
from fltp_flower.clientapp.data import load_client_data
from fltp_flower.config import RunConfig
from fltp_flower.data.complexity import complexity
from fltp_flower.flower_processes import QUIET_FLOWER_ENV
from fltp_flower.models.registry import model_family
from fltp_flower.recording.mcap_log import read_log
from fltp_flower.serverapp.app import main as fltp_main

pytestmark = pytest.mark.slow
BASE = {"data": "synthetic:tiny", "model": "hivt-64", "batch-size": 16, "local-epochs": 1, "lr": 0.003, "seed": 7,
        "val-size": 8, "record-scenes": 0, "strategy": "fltp-dr", "nu": 1,
        "num-clients": 4}  # the ServerApp waits for the 4 simulated nodes to connect
SERVER = {**BASE, "f1": 0.75, "num-server-rounds": 1}
CLIP = 0.05  # client-side DP clipping norm, far below the unclipped update's norm
CONFIGS: dict[str, dict[str, object]] = {
    "builtin": {},
    "fedavg": {"aggregator": "fedavg", "aggregator-args": "fraction_evaluate=0.0"},  # Flower's own FedAvg
    "fedprox": {"aggregator": "fedprox", "aggregator-args": "proximal_mu=1.0"},
    "fedadam": {"aggregator": "fedadam"},
    "fedyogi": {"aggregator": "fedyogi"},
    "fedadagrad": {"aggregator": "fedadagrad"},
    "fedavgm": {"aggregator": "fedavgm"},
    "fedmedian": {"aggregator": "fedmedian"},
    "fedtrimmedavg": {"aggregator": "fedtrimmedavg", "aggregator-args": "beta=0.34"},  # drops 1 of 3 each side
    "krum": {"aggregator": "krum", "aggregator-args": "num_malicious_nodes=0"},
    "multikrum": {"aggregator": "multikrum", "aggregator-args": "num_malicious_nodes=0,num_nodes_to_select=3"},
    "bulyan": {"aggregator": "bulyan", "aggregator-args": "num_malicious_nodes=0"},
    "dp-server": {"dp": "server-fixed", "dp-clip-norm": 1.0, "dp-noise-multiplier": 0.5},
    "dp-client": {"dp": "client-fixed", "dp-clip-norm": CLIP, "dp-noise-multiplier": 0.0},
}
# one vehicle of four returns g - 30 (t - g) in every round (docs/faults.md: at s = 1 the effect is lost in the
# noise of 2 rounds on the tiny city); all four train, from the early checkpoint, so honest rounds improve it
POISON = {"strategy": "fltp", "f1": 1.0, "num-server-rounds": 2, "init": "builtin:hivt-64-early"}
ATTACK = {"attack": "sign-flip", "attack-clients": "0", "attack-scale": 30.0}
ROBUST = {"fedavg": {}, "trimmed": {"aggregator": "fedtrimmedavg", "aggregator-args": "beta=0.25"},  # 1 of 4 cut
          "krum": {"aggregator": "krum", "aggregator-args": "num_malicious_nodes=1"}}
for _name, _keys in ROBUST.items():
    CONFIGS[f"honest-{_name}"] = {**POISON, **_keys}
    CONFIGS[f"poisoned-{_name}"] = {**POISON, **_keys, **ATTACK}
MARGIN = 0.01  # m of minADE: the attack costs FedAvg several times this
# what selection reveals (docs/threat-model.md §6): public normalisation bounds and noisy loss / κ̄_c reports
EPS = 0.5
CONFIGS["public-noisy"] = {"norm": "public", "report-epsilon": EPS, "loss-clip": 8.0}
REFUSED = {"bad-attack": lambda table: {"attack": "sign-flip"}, "node-ids": lambda table: {"node-ids": str(table)}}
CLASS = {"builtin": "FedAvg (built-in, streaming)", "fedavg": "FedAvg", "fedprox": "FedProx", "fedadam": "FedAdam",
         "fedyogi": "FedYogi", "fedadagrad": "FedAdagrad", "fedavgm": "FedAvgM", "fedmedian": "FedMedian",
         "fedtrimmedavg": "FedTrimmedAvg", "krum": "Krum", "multikrum": "MultiKrum", "bulyan": "Bulyan",
         "dp-server": "FedAvg", "dp-client": "FedAvg", "public-noisy": "FedAvg (built-in, streaming)", **{f"{k}-{a}": c for a, c in (
             ("fedavg", "FedAvg (built-in, streaming)"), ("trimmed", "FedTrimmedAvg"), ("krum", "Krum"))
             for k in ("honest", "poisoned")}}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Each configuration's output folder, after one FLTP-DR round on 4 simulated vehicles (3 trained)."""
    from flwr.simulation import run_simulation

    root = tmp_path_factory.mktemp("aggregators")
    server = ServerApp()
    refusals: dict[str, list[str]] = {}

    @server.main()
    def main(grid: Grid, context: Context) -> None:
        def run(name: str, run_config: dict) -> None:
            tiny_client_app.write_run_config(run_config)
            fltp_main(grid, Context(run_id=context.run_id, node_id=context.node_id, node_config={},
                                    state=RecordDict(), run_config=run_config))

        for name, extra in CONFIGS.items():
            run(name, {**SERVER, **extra, "output-dir": str(root / name)})
        # refused in one line before anything is written: a malformed attack (no attacking clients), and the
        # operator's node-ids file in a simulation (its nodes have no registered keys)
        table = root / "node-ids.csv"
        table.write_text(f"0,sha256:{'0' * 64}\n")
        for name, extra in REFUSED.items():
            with contextlib.redirect_stdout(io.StringIO()) as said:
                run(name, {**SERVER, **extra(table), "output-dir": str(root / name)})
            refusals[name] = [line for line in said.getvalue().splitlines() if "[fltp]" in line]

    with pytest.MonkeyPatch.context() as mp:
        for key, value in {**QUIET_FLOWER_ENV, "OMP_NUM_THREADS": "1"}.items():
            mp.setenv(key, value)
        mp.setenv("PYTHONPATH", os.environ.get("PYTHONPATH", ""))  # Ray's backend rewrites it; restored after
        mp.setenv("FLTP_DATA_HOME", str(root / "data"))  # the tiny city, generated here (server and clients)
        mp.setenv(tiny_client_app.RUN_CONFIG_FILE, str(root / "run-config.json"))
        run_simulation(server_app=server, client_app=tiny_client_app.app, num_supernodes=4,
                       backend_config={"client_resources": {"num_cpus": 1, "num_gpus": 0.0},
                                       "init_args": {"num_cpus": 2}})
    for name, start in {"bad-attack": "run-config attack='sign-flip' needs attack-clients",
                        "node-ids": "node-ids needs a deployment with SuperNode"}.items():
        assert not (root / name).exists(), name
        assert len(refusals[name]) == 1 and refusals[name][0].startswith(f"[fltp] cannot start: {start}"), refusals
    out = {}
    for name in CONFIGS:
        found = sorted((root / name).glob("*/final_model.pt"))
        assert len(found) == 1, f"{name}: the run did not finish ({list((root / name).glob('*/*'))})"
        out[name] = found[0].parent
    return out


def _flat(state: dict[str, torch.Tensor]) -> np.ndarray:
    return np.concatenate([v.numpy().ravel().astype(np.float64) for v in state.values() if v.is_floating_point()])


def _final(run: Path) -> np.ndarray:
    return _flat(torch.load(run / "final_model.pt"))


def _initial() -> np.ndarray:
    torch.manual_seed(int(SERVER["seed"]))  # as the ServerApp builds it
    return _flat(model_family(str(SERVER["model"])).build(dropout=0.1).state_dict())


def test_every_aggregator_and_dp_mode_runs_fltp_dr_with_the_same_selection(runs: dict[str, Path]) -> None:
    picks = {}
    for name, run in runs.items():
        if name.startswith(("honest-", "poisoned-")) or name == "public-noisy":
            continue
        log = read_log(run / "rounds.mcap")
        (agg,) = log["/fl/aggregation"]
        assert agg["aggregator"] == CLASS[name], name
        assert agg["dp"] == {"dp-server": "server-fixed", "dp-client": "client-fixed"}.get(name, "none"), name
        assert not log["/fl/round/failures"], (name, log["/fl/round/failures"])
        (selection,) = [m for m in log["/fl/round/selection"] if m["round"] == 1]
        rules = sorted(x["rule"] for x in selection["rules"])
        assert rules == ["top-complexity", "top-loss", "top-loss"], (name, rules)
        (train,) = [m for m in log["/fl/round/train"] if m["round"] == 1]
        assert sorted(x["id"] for x in train["clients"]) == sorted(x["id"] for x in selection["rules"])
        picks[name] = sorted(x["id"] for x in selection["rules"])
        final = _final(run)
        assert np.isfinite(final).all(), name
        assert all(math.isfinite(m["metrics"]["minADE"]) for m in log["/fl/round/eval"])
    assert len({tuple(p) for p in picks.values()}) == 1, picks  # who trains does not depend on how they combine


def test_the_aggregates_relate_as_their_maths_says(runs: dict[str, Path]) -> None:
    initial, final = _initial(), {name: _final(runs[name]) for name in CONFIGS
                                  if not name.startswith(("honest-", "poisoned-")) and name != "public-noisy"}
    step = {name: float(np.linalg.norm(f - initial)) for name, f in final.items()}
    assert step["builtin"] > 0
    # Flower's FedAvg on the validated updates is the built-in streaming weighted mean
    np.testing.assert_allclose(final["fedavg"], final["builtin"], rtol=0, atol=1e-6)
    # the proximal term (mu = 1) holds each client nearer the global model
    assert step["fedprox"] < step["builtin"]
    # a trimmed mean that drops one of three on each side is the median
    np.testing.assert_allclose(final["fedtrimmedavg"], final["fedmedian"], rtol=0, atol=1e-6)
    # MultiKrum keeping all three takes their sample-weighted mean; FedAvgM without momentum is FedAvg in round 1
    np.testing.assert_allclose(final["multikrum"], final["builtin"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(final["fedavgm"], final["builtin"], rtol=0, atol=1e-6)
    for name in ("fedadam", "fedyogi", "fedadagrad", "fedmedian", "krum", "bulyan", "dp-server"):
        assert not np.allclose(final[name], final["builtin"], rtol=0, atol=1e-6), name  # a different rule
    # client-side clipping: every update clipped to CLIP on the vehicle, so their mean moves at most CLIP
    assert step["builtin"] > 2 * CLIP and step["dp-client"] <= CLIP * (1 + 1e-4)


def test_dp_runs_record_their_settings_and_the_accounted_epsilon(runs: dict[str, Path]) -> None:
    log = read_log(runs["dp-server"] / "rounds.mcap")
    (agg,) = log["/fl/aggregation"]
    assert agg["clip_norm"] == 1.0 and agg["noise_multiplier"] == 0.5 and agg["num_sampled_clients"] == 3
    assert agg["noise_stdv"] == pytest.approx(0.5 * 1.0 / 3)
    assert agg["accountant"]["sampling"] == "no-amplification" and agg["accountant"]["population"] == 4
    (spent,) = log["/fl/round/update-privacy"]
    assert spent["round"] == 1 and spent["releases"] == 1 and 0 < spent["epsilon"] < math.inf
    client = read_log(runs["dp-client"] / "rounds.mcap")
    assert client["/fl/aggregation"][0]["accountant"]["method"] == "none"  # no noise: clipping only, no epsilon
    assert not client["/fl/round/update-privacy"]


def _norms(run: Path, rnd: int = 1) -> dict[int, float]:
    (train,) = [m for m in read_log(run / "rounds.mcap")["/fl/round/train"] if m["round"] == rnd]
    return {c["id"]: c["update_norm"] for c in train["clients"]}


def test_the_round_log_records_each_update_norm_as_the_server_received_it(runs: dict[str, Path]) -> None:
    step = float(np.linalg.norm(_final(runs["builtin"]) - _initial()))
    plain, clipped = _norms(runs["builtin"]), _norms(runs["dp-client"])
    assert sorted(plain) == sorted(clipped) and min(plain.values()) > 2 * CLIP
    assert step <= max(plain.values()) * (1 + 1e-6)  # a weighted mean moves no further than its farthest update
    assert all(n <= CLIP * (1 + 1e-4) for n in clipped.values()), clipped  # clipped on the vehicle
    # the attacker sends g - 30 (t - g): the same local update as its honest run, 30 times as long
    honest, poisoned = _norms(runs["honest-fedavg"]), _norms(runs["poisoned-fedavg"])
    assert poisoned[0] == pytest.approx(30 * honest[0], rel=1e-3)
    assert {c: poisoned[c] for c in (1, 2, 3)} == pytest.approx({c: honest[c] for c in (1, 2, 3)}, rel=1e-6)


def _min_ade(run: Path) -> dict[int, float]:
    log = read_log(run / "rounds.mcap")
    assert not log["/fl/round/failures"], log["/fl/round/failures"]  # the poisoned update passes every check
    for m in log["/fl/round/train"]:  # all four trained, the attacker included, in both rounds
        assert sorted(c["id"] for c in m["clients"]) == [0, 1, 2, 3]
    return {m["round"]: float(m["metrics"]["minADE"]) for m in log["/fl/round/eval"]}


def test_a_sign_flipping_vehicle_degrades_fedavg_but_not_a_trimmed_mean_or_krum(runs: dict[str, Path]) -> None:
    ade = {name: _min_ade(runs[name]) for name in CONFIGS if name.startswith(("honest-", "poisoned-"))}
    for name, values in ade.items():
        assert sorted(values) == [0, 1, 2] and values[0] == ade["honest-fedavg"][0], name  # same initial model
    assert min(ade["honest-fedavg"][1], ade["honest-fedavg"][2]) < ade["honest-fedavg"][0]  # honest rounds help
    # FedAvg: the attacker moves the model, and its first round makes it worse than before
    assert ade["poisoned-fedavg"][2] > ade["honest-fedavg"][2] + MARGIN, ade
    assert ade["poisoned-fedavg"][1] > ade["poisoned-fedavg"][0], ade
    # a trimmed mean cutting one of four at each end keeps the attacked run as good as its honest run
    assert ade["poisoned-trimmed"][2] <= ade["honest-trimmed"][2] + MARGIN, ade
    # Krum (f = 1) never picks the far-away attacker, whose presence leaves the honest updates' scores unchanged:
    # the attacked run is the honest run
    np.testing.assert_allclose(_final(runs["poisoned-krum"]), _final(runs["honest-krum"]), rtol=0, atol=1e-6)


def test_public_bounds_and_noisy_reports_are_what_the_clients_computed_and_spent(runs: dict[str, Path],
                                                                                   monkeypatch) -> None:
    """norm = "public", report-epsilon = 0.5: κ̄_c in the log is each client's public-bound κ plus its seeded noise
    (the run seed: no secret), ε adds up by basic composition, and FLTP-DR selects on the noisy values."""
    log = read_log(runs["public-noisy"] / "rounds.mcap")
    assert not log["/fl/round/failures"] and log["/fl/run"][0]["config"]["norm"] == "public"
    monkeypatch.setenv("FLTP_DATA_HOME", str(runs["public-noisy"].parents[1] / "data"))
    cfg = RunConfig.from_flower({**SERVER, **CONFIGS["public-noisy"]})
    noise = RP.report_noise(cfg.report_epsilon, cfg.loss_clip)
    asked = RP.query_bytes([(P.FEATURE_MIN, RP.PUBLIC_NORM.fmin.tobytes()),
                            (P.FEATURE_MAX, RP.PUBLIC_NORM.fmax.tobytes()),
                            (P.SCALE, np.float64(RP.PUBLIC_NORM.s).tobytes())])
    kappa = {c["id"]: c["kappa_mean"] for c in log["/fl/clients"][0]["clients"]}
    assert sorted(kappa) == [0, 1, 2, 3]
    for c, logged in kappa.items():
        features = load_client_data({"partition-id": c, "num-partitions": 4}, cfg).features
        clean = float(complexity(RP.public_features(features), RP.PUBLIC_NORM).mean())
        assert logged == pytest.approx(RP.noisy_kappa(clean, noise, cfg.seed, c, asked), abs=1e-12)
    privacy = {m["round"]: m for m in log["/fl/round/report-privacy"]}
    assert sorted(privacy) == [0, 1] and privacy[0]["epsilon_total"] == pytest.approx(EPS)
    assert privacy[1]["loss_reports_now"] == [0, 1, 2, 3]
    assert {c["id"]: c["epsilon"] for c in privacy[1]["clients"]} == pytest.approx(dict.fromkeys(range(4), 2 * EPS))
    assert privacy[1]["loss_range"] == [0.0, 8.0] and privacy[1]["kappa_range"] == [0.0, 9.0]
    loss = {v["id"]: v["loss"] for v in log["/fl/round/candidates"][0]["values"] if "loss" in v}
    top = max(kappa, key=lambda c: (kappa[c], -c))
    rest = sorted((c for c in loss if c != top), key=lambda c: (-loss[c], c))[:2]
    rules = {x["id"]: x["rule"] for x in log["/fl/round/selection"][0]["rules"]}
    assert rules == {top: "top-complexity", rest[0]: "top-loss", rest[1]: "top-loss"}
