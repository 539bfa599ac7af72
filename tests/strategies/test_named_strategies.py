"""The named strategies (`fltp_flower.strategies`: FLTP, FLTPNLL, FLTPAU, FLTPDR, ...) outside this app: with a
tiny numpy linear-regression ClientApp (tests/support/linreg_app.py), in-process and through Flower's simulation
engine. They must build the same selector as the run config does (`build_selector`), select as their rule says,
record it, and aggregate the selected clients' updates into a model that approaches the known optimum."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from flwr.app import ArrayRecord, ConfigRecord, Context, MetricRecord
from flwr.serverapp import Grid, ServerApp
from support import linreg_app as toy
from support.grid_inprocess import InProcessGrid

from fltp_flower.config import RunConfig
from fltp_flower.flower_processes import QUIET_FLOWER_ENV
from fltp_flower.recording.mcap_log import RoundLog, read_log
from fltp_flower.serverapp.run import build_selector
from fltp_flower.strategies import (
    FLTP,
    FLTPAU,
    FLTPDR,
    FLTPNLL,
    STRATEGIES,
    FLTPDRProb,
    HighLoss,
    HighRankRandom,
    Oort,
    PowerOfChoice,
    Random,
    SelectionStrategy,
    strategy_class,
)

C = 4
ROUNDS = 3
TRAIN_CONFIG = {"lr": 0.1, "local-epochs": 3}
DOCS = Path(__file__).resolve().parents[2] / "docs" / "strategies.md"


# ------------------------------------------------------------------ helpers
def _policy(selector: Any) -> tuple[str, dict[str, Any]]:
    """A selector's class and parameters (nested state such as a loss cache as its state_dict)."""
    params = {k: (v.state_dict() if hasattr(v, "state_dict") else v) for k, v in vars(selector).items()}
    return type(selector).__name__, params


def _drive(selector: Any, seed: int, num_clients: int, rounds: int = 4) -> list[tuple]:
    """The selector's queries and selections over `rounds` rounds of random values (seeded)."""
    rng, data = np.random.default_rng(seed), np.random.default_rng(seed + 1)
    ids = list(range(num_clients))
    static = {"kappa": {c: float(data.random()) for c in ids}, "num-examples": {c: float(10 + c) for c in ids}}
    out = []
    for r in range(1, rounds + 1):
        query = selector.query(ids, static, r, rng)
        values = {**static, **{k: {c: float(data.random()) for c in query.clients} for k in query.keys}} \
            if query else dict(static)
        selection = selector.select(ids, values, r, rng)
        selector.observe(r, {"loss": {c: float(data.random()) for c in selection.clients},
                             "num-examples": {c: 10.0 for c in selection.clients}})
        out.append((query, selection.clients, selection.rule))
    return out


def _grid() -> InProcessGrid:
    return InProcessGrid(toy.app, {n: {"partition-id": n, "num-partitions": C} for n in range(C)}, {})


def _distance(arrays: ArrayRecord) -> float:
    w, b = toy.unpack(arrays)
    return float(np.linalg.norm(np.r_[w - toy.W_TRUE, b - toy.B_TRUE]))


def _global_constants() -> tuple[np.ndarray, np.ndarray]:
    feats = [toy.features(toy.client_data(c)[0]) for c in range(C)]
    return np.min([f.min(axis=0) for f in feats], axis=0), np.max([f.max(axis=0) for f in feats], axis=0)


def _by_round(log: dict, topic: str) -> dict[int, dict]:
    return {m["round"]: m for m in log[topic]}


# --------------------------------------------- the same policy as the run config
CONFIGS = [  # (C, run config): the paper's fractions, the test federations', a loss cache
    (30, {"f1": 0.1, "f2": 0.3, "nu": 2, "seed": 1}),
    (4, {"f1": 0.5, "f2": 0.75, "nu": 1, "seed": 3}),
    (10, {"f1": 0.3, "f2": 0.5, "nu": 3, "max-staleness": 2, "seed": 7}),
]


@pytest.mark.parametrize("name", sorted(STRATEGIES))
@pytest.mark.parametrize(("num_clients", "run_config"), CONFIGS)
def test_each_class_builds_the_selector_of_build_selector(name: str, num_clients: int, run_config: dict) -> None:
    cfg = RunConfig.from_flower({**run_config, "strategy": name})
    strategy = strategy_class(name).from_run_config(cfg, num_clients)
    expected = build_selector(cfg, num_clients)
    assert _policy(strategy.selector) == _policy(expected)
    assert strategy.k1 == expected.k1 and strategy.seed == cfg.seed
    assert _drive(strategy.selector, cfg.seed, num_clients) == _drive(expected, cfg.seed, num_clients)


def test_constructor_keywords_are_the_papers_parameters() -> None:
    assert FLTPNLL(fraction_train=0.1, fraction_query=0.3, num_clients=100).selector.k2 == 30
    assert FLTPAU(fraction_train=0.1, fraction_query=0.15, num_clients=100).selector.name == "fltp-au"
    dr = FLTPDR(fraction_train=0.3, nu=15, num_clients=100)
    assert (dr.k1, dr.selector.nu, dr.selector.cache) == (30, 15, None)
    assert FLTPDR(fraction_train=0.3, num_clients=100).selector.nu == 15  # nu None: ⌊k1/2⌋, the paper's best
    assert FLTPDRProb(fraction_train=0.2, nu=1, max_staleness=3, num_clients=10).selector.cache.max_staleness == 3
    assert HighLoss(fraction_train=0.2, num_clients=10).selector.nu == 0
    assert HighRankRandom(fraction_train=0.2, nu=2, num_clients=10).selector.nu == 2
    assert PowerOfChoice(fraction_train=0.2, fraction_query=0.5, num_clients=10).selector.d == 5
    assert Oort(fraction_train=0.2, cut_off=0.9, num_clients=10).selector.cut_off == 0.9
    assert type(Random(num_clients=10).selector) is type(FLTP(num_clients=10).selector)
    assert FLTP().k1 is None  # C unknown until the clients register
    for bad in (lambda: FLTPNLL(fraction_train=0.3, fraction_query=0.1), lambda: FLTP(fraction_train=0.0),
                lambda: FLTPDR(fraction_train=0.1, nu=5, num_clients=10), lambda: FLTPDR(nu=-1),
                lambda: Oort(min_exploration=0.95), lambda: PowerOfChoice(fraction_train=0.5, fraction_query=0.2,
                                                                          num_clients=10)):
        with pytest.raises(ValueError):
            bad()
    with pytest.raises(ValueError, match="unknown strategy"):
        strategy_class("fedavg")


def test_docs_name_every_class_and_parameter() -> None:
    text = DOCS.read_text()
    for cls in {*STRATEGIES.values(), SelectionStrategy}:
        assert f"`{cls.__name__}`" in text, cls.__name__
    for word in ("fraction_train", "fraction_query", "nu", "max_staleness", "num_clients", "query_timeout",
                 "query.describe", "query.complexity", "query.values", "client-id", "kappa-mean", "duration-s"):
        assert word in text, word


# ------------------------------------------------------ in process (no engine)
def test_num_clients_defaults_to_the_registered_clients_and_resumes(tmp_path: Path) -> None:
    lazy, eager = FLTPDR(fraction_train=0.5, nu=1, seed=2), FLTPDR(fraction_train=0.5, nu=1, seed=2, num_clients=C)
    for s in (lazy, eager):
        s.start(_grid(), toy.initial_arrays(), num_rounds=2, train_config=ConfigRecord(TRAIN_CONFIG))
    assert lazy.num_clients == C and _policy(lazy.selector) == _policy(eager.selector)
    assert lazy.selections == eager.selections and sorted(lazy.selections) == [1, 2]
    # resumed after round 1 from the state_dict, before C is known: round 2 as if never stopped
    first = FLTPDR(fraction_train=0.5, nu=1, seed=2)
    grid = _grid()
    arrays = first.start(grid, toy.initial_arrays(), num_rounds=1, train_config=ConfigRecord(TRAIN_CONFIG)).arrays
    again = FLTPDR(fraction_train=0.5, nu=1, seed=2)
    again.load_state_dict(first.state_dict())
    again.start_round = 2
    again.start(grid, arrays, num_rounds=2, train_config=ConfigRecord(TRAIN_CONFIG))
    assert again.selections[2] == lazy.selections[2]


# ------------------------------------------------ Flower's simulation engine
@dataclass
class Run:
    strategy: SelectionStrategy
    result: Any
    arrays: dict[int, ArrayRecord]  # the global model after each round (0 = initial)
    log: dict[str, list[dict]]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Run]:
    """FLTPDR, then FLTPNLL, 3 rounds each on 4 simulated SuperNodes running the toy ClientApp."""
    from flwr.simulation import run_simulation

    out = tmp_path_factory.mktemp("named-strategies")
    runs: dict[str, Run] = {}
    server = ServerApp()
    strategies = {"dr": lambda log: FLTPDR(fraction_train=0.5, nu=1, seed=3, round_log=log),
                  "nll": lambda log: FLTPNLL(fraction_train=0.5, fraction_query=0.75, seed=5, round_log=log)}

    @server.main()
    def main(grid: Grid, context: Context) -> None:
        for name, make in strategies.items():
            history: dict[int, ArrayRecord] = {}

            def central(server_round: int, arrays: ArrayRecord, history: dict = history) -> MetricRecord:
                history[server_round] = arrays
                return MetricRecord({"distance": _distance(arrays)})

            with RoundLog(out / f"{name}.mcap") as log:
                strategy = make(log)
                result = strategy.start(grid, toy.initial_arrays(), num_rounds=ROUNDS,
                                        train_config=ConfigRecord(TRAIN_CONFIG), evaluate_fn=central)
            runs[name] = Run(strategy, result, history, read_log(out / f"{name}.mcap"))

    with pytest.MonkeyPatch.context() as mp:
        for key, value in {**QUIET_FLOWER_ENV, "OMP_NUM_THREADS": "1"}.items():
            mp.setenv(key, value)
        mp.setenv("PYTHONPATH", os.environ.get("PYTHONPATH", ""))  # Ray's backend rewrites it; restored after
        run_simulation(server_app=server, client_app=toy.app, num_supernodes=C,
                       backend_config={"client_resources": {"num_cpus": 1, "num_gpus": 0.0},
                                       "init_args": {"num_cpus": 1}})
    assert sorted(runs) == ["dr", "nll"], "the ServerApp did not finish both strategies"
    return runs


def _losses_under(arrays: ArrayRecord) -> dict[int, dict[str, float]]:
    w, b = toy.unpack(arrays)
    return {c: toy.selection_values(w, b, *toy.client_data(c)) for c in range(C)}


def _check_fedavg_and_progress(run: Run) -> None:
    """Each round's global model = the sample-weighted mean of the selected clients' local updates; the
    distance to the optimum shrinks every round."""
    train = _by_round(run.log, "/fl/round/train")
    for r in range(1, ROUNDS + 1):
        w0, b0 = toy.unpack(run.arrays[r - 1])
        updates, counts = [], []
        for c in sorted(run.strategy.selections[r]):
            x, y = toy.client_data(c)
            w, b = toy.local_train(w0, b0, x, y, TRAIN_CONFIG["lr"], TRAIN_CONFIG["local-epochs"])
            updates.append(np.r_[w.astype(np.float32), np.float32(b)].astype(np.float64))
            counts.append(len(y))
        expected = np.average(updates, axis=0, weights=counts)
        w, b = toy.unpack(run.arrays[r])
        np.testing.assert_allclose(np.r_[w, b], expected, rtol=1e-5, atol=1e-6)
        assert sorted(x["id"] for x in train[r]["clients"]) == sorted(run.strategy.selections[r])
        assert run.result.train_metrics_clientapp[r]["num-examples"] == sum(counts)
    distance = {r: float(m["distance"]) for r, m in run.result.evaluate_metrics_serverapp.items()}
    assert sorted(distance) == list(range(ROUNDS + 1))
    assert all(distance[r] < distance[r - 1] for r in range(1, ROUNDS + 1)), distance
    assert distance[ROUNDS] < 0.5 * distance[0], distance
    assert _distance(run.result.arrays) == pytest.approx(distance[ROUNDS])


@pytest.mark.slow
def test_fltpdr_in_simulation_trains_the_top_complexity_then_the_top_loss_clients(simulated: dict) -> None:
    run = simulated["dr"]
    assert not run.log["/fl/round/failures"]
    clients = {c["id"]: c for c in run.log["/fl/clients"][0]["clients"]}
    fmin, fmax = _global_constants()  # the server combined every client's min/max and sent them back
    kappa = {c: toy.kappa_mean(toy.client_data(c)[0], fmin, fmax, toy.SCALE) for c in range(C)}
    assert {c: clients[c]["kappa_mean"] for c in clients} == pytest.approx(kappa, rel=1e-9)
    assert max(kappa, key=kappa.get) == 3  # the widest inputs
    candidates, selection = _by_round(run.log, "/fl/round/candidates"), _by_round(run.log, "/fl/round/selection")
    for r in range(1, ROUNDS + 1):
        truth = _losses_under(run.arrays[r - 1])  # every client's loss under the global model w_{r-1}
        logged = {v["id"]: v["loss"] for v in candidates[r]["values"] if "loss" in v}
        assert candidates[r]["queried"] == list(range(C))
        assert logged == pytest.approx({c: truth[c]["loss"] for c in range(C)}, rel=1e-9)
        top_loss = max((c for c in range(C) if c != 3), key=lambda c: (truth[c]["loss"], -c))
        rules = {x["id"]: x["rule"] for x in selection[r]["rules"]}
        assert rules == {3: "top-complexity", top_loss: "top-loss"}
        assert selection[r]["strategy"] == "fltp-dr" and run.strategy.selections[r] == rules
    assert run.strategy.selections[1] == {3: "top-complexity", 2: "top-loss"}  # wide inputs, zero model
    assert run.strategy.selections[ROUNDS] == {3: "top-complexity", 0: "top-loss"}  # near w*: the noisiest
    _check_fedavg_and_progress(run)


@pytest.mark.slow
def test_fltpnll_in_simulation_trains_the_candidates_with_the_largest_nll(simulated: dict) -> None:
    run = simulated["nll"]
    assert not run.log["/fl/round/failures"]
    candidates, selection = _by_round(run.log, "/fl/round/candidates"), _by_round(run.log, "/fl/round/selection")
    assert candidates[1]["queried"] == [] and set(run.strategy.selections[1].values()) == {"uniform"}
    assert len(run.strategy.selections[1]) == 2
    replay, rng = build_selector(RunConfig(strategy="fltp-nll", f1=0.5, f2=0.75), C), np.random.default_rng(5)
    for r in range(1, ROUNDS + 1):
        pool = candidates[r]["pool"]
        query = replay.query(pool, {}, r, rng)
        assert candidates[r]["queried"] == (sorted(query.clients) if query else [])
        logged = {v["id"]: v["nll"] for v in candidates[r]["values"] if "nll" in v}
        assert sorted(logged) == candidates[r]["queried"]  # only the candidates report a value
        truth = _losses_under(run.arrays[r - 1])
        assert logged == pytest.approx({c: truth[c]["nll"] for c in logged}, rel=1e-9)
        expected = replay.select(pool, {"nll": logged}, r, rng)
        rules = {x["id"]: x["rule"] for x in selection[r]["rules"]}
        assert rules == expected.rule == run.strategy.selections[r]
        if r > 1:
            assert len(logged) == 3 and set(rules.values()) == {"top-nll"}
            assert sorted(rules) == sorted(sorted(logged, key=lambda c: (-logged[c], c))[:2])
    _check_fedavg_and_progress(run)
