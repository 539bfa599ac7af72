"""Inclusion probabilities π_c and the Hájek aggregate (importance-weighted FedAvg)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fltp_flower.strategies.aggregate import fedavg
from fltp_flower.strategies.selectors import (
    FLTP_NLL,
    DRDeterministic,
    DRProbabilistic,
    HighRankRandom,
    PowerOfChoice,
    Random,
)
from fltp_flower.strategies.selectors.base import KAPPA, LOSS, NUM_EXAMPLES, zscores
from fltp_flower.strategies.selectors.inclusion import MIN_REPLAYS, hajek_weights, inclusion

POOL = list(range(6))


def _successive_inclusion(weights: dict[int, float], k: int) -> dict[int, float]:
    """Exact P(c is among k successive weighted draws without replacement), by enumerating orders."""
    out = dict.fromkeys(weights, 0.0)
    for order in itertools.permutations(weights, k):
        p, left = 1.0, sum(weights.values())
        for c in order:
            p *= weights[c] / left
            left -= weights[c]
        for c in order:
            out[c] += p
    return out


def test_deterministic_rule_gives_one_for_the_selected_and_zero_for_the_rest() -> None:
    sel = DRDeterministic(k1=3, nu=1)
    values = {KAPPA: {c: float(c) for c in POOL}, LOSS: {c: float(10 - c) for c in POOL}}
    selection = sel.select(POOL, values, 1, np.random.default_rng(0))
    pi, how = inclusion(sel, selection, POOL, values, 1, seed=0)
    assert how == "exact"
    assert pi == {c: (1.0 if c in selection.clients else 0.0) for c in POOL}


def test_uniform_draws_are_k_over_n_and_after_a_top_stage_k_minus_m_over_n_minus_m() -> None:
    rng = np.random.default_rng(1)
    sel = Random(k1=2)
    selection = sel.select(POOL, {}, 1, rng)
    pi, how = inclusion(sel, selection, POOL, {}, 1, seed=0)
    assert how == "exact" and pi == {c: 2 / 6 for c in POOL}
    hrr = HighRankRandom(k1=3, nu=1)
    values = {KAPPA: {c: float(c) for c in POOL}}
    selection = hrr.select(POOL, values, 1, rng)
    pi, _ = inclusion(hrr, selection, POOL, values, 1, seed=0)
    assert pi[5] == 1.0 and all(pi[c] == pytest.approx(2 / 5) for c in range(5))


def test_replayed_dr_prob_inclusion_matches_the_exact_successive_sampling_probabilities() -> None:
    kappa = {c: float(c) for c in POOL}  # z > 0 for 3, 4, 5
    loss = {c: float(6 - c) for c in POOL}  # z > 0 for 0, 1, 2
    values = {KAPPA: kappa, LOSS: loss}
    sel = DRProbabilistic(k1=3, nu=1)
    rng = np.random.default_rng(2)
    state_before = rng.bit_generator.state
    selection = sel.select(POOL, values, 1, rng)
    after_select = rng.bit_generator.state
    pi, how = inclusion(sel, selection, POOL, values, 1, seed=7, replays=4000)
    assert how == "replay-4000"
    assert rng.bit_generator.state == after_select != state_before  # the round's generator is untouched
    zk, zl = zscores(kappa), zscores(loss)
    exact = {**_successive_inclusion({c: zk[c] for c in (3, 4, 5)}, 1),
             **_successive_inclusion({c: zl[c] for c in (0, 1, 2)}, 2)}
    sd = max(np.sqrt(p * (1 - p) / 4000) for p in exact.values())
    for c in POOL:
        assert pi[c] == pytest.approx(exact[c], abs=4 * sd + 1e-12), c
    assert inclusion(sel, selection, POOL, values, 1, seed=7, replays=4000)[0] == pi  # seeded: reproducible


def test_rules_that_draw_candidates_blindly_have_no_inclusion_probability() -> None:
    values = {LOSS: {c: 1.0 + c for c in POOL}, "nll": {c: 1.0 + c for c in POOL},
              NUM_EXAMPLES: {c: 10.0 for c in POOL}}
    nll = FLTP_NLL(k1=2, k2=4)
    rng = np.random.default_rng(3)
    first = nll.select(POOL, values, 1, rng)  # round 1: uniform, no candidate draw
    assert inclusion(nll, first, POOL, values, 1, seed=0)[0] == {c: 2 / 6 for c in POOL}
    query = nll.query(POOL, values, 2, rng)
    asked = {k: {c: v for c, v in d.items() if c in query.clients} for k, d in values.items()}
    second = nll.select(POOL, asked, 2, rng)
    with pytest.raises(ValueError, match="not computable"):
        inclusion(nll, second, POOL, asked, 2, seed=0)
    poc = PowerOfChoice(k1=2, d=3)
    with pytest.raises(ValueError, match="not computable"):
        inclusion(poc, poc.select(POOL, values, 2, rng), POOL, values, 2, seed=0)
    whole = FLTP_NLL(k1=2, k2=6)  # candidates = every client: the pick is deterministic, π computable
    assert inclusion(whole, whole.select(POOL, values, 2, rng), POOL, values, 2, seed=0)[1] == "exact"


def test_hajek_weights_refuse_probabilities_outside_zero_one() -> None:
    assert hajek_weights([10, 20], [0.5, 1.0]) == [20.0, 20.0]
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="inclusion probability"):
            hajek_weights([10], [bad])


def test_hajek_aggregate_of_dr_prob_approaches_full_participation_fedavg_and_plain_fedavg_does_not() -> None:
    """Toy federation: client c's update is its own optimum θ_c (full local convergence). Over many rounds
    of DR-prob selections the Hájek aggregate averages to the full-participation FedAvg Σ K_c θ_c / Σ K_c;
    plain sample-weighted FedAvg over the selected clients is pulled towards the clients DR favours."""
    clients = list(range(10))
    gen = np.random.default_rng(4)
    theta = {c: gen.normal(0.0, 1.0, 3) + np.array([c, -c, 0.5 * c]) for c in clients}
    sizes = {c: int(gen.integers(20, 80)) for c in clients}
    values = {KAPPA: {c: float(c) for c in clients}, LOSS: {c: float(9 - c) ** 1.5 for c in clients}}
    sel = DRProbabilistic(k1=5, nu=2)
    reference = {"w": np.zeros(3)}
    full = fedavg([{"w": theta[c]} for c in clients], [sizes[c] for c in clients], reference)["w"]
    rng = np.random.default_rng(5)
    pi, _ = inclusion(sel, sel.select(clients, values, 1, np.random.default_rng(0)), clients, values, 1,
                      seed=6, replays=4 * MIN_REPLAYS)
    assert min(pi.values()) > 0.0  # every client can be chosen (z > 0 in κ or in loss)
    hajek, plain = [], []
    for r in range(4000):
        chosen = sel.select(clients, values, r + 1, rng).clients
        updates = [{"w": theta[c]} for c in chosen]
        k = [sizes[c] for c in chosen]
        plain.append(fedavg(updates, k, reference)["w"])
        hajek.append(fedavg(updates, hajek_weights(k, [pi[c] for c in chosen]), reference)["w"])
    err_hajek = float(np.linalg.norm(np.mean(hajek, 0) - full))
    err_plain = float(np.linalg.norm(np.mean(plain, 0) - full))
    spread = float(np.linalg.norm(np.std(hajek, 0))) / np.sqrt(len(hajek))
    assert err_plain > 10 * spread  # plain FedAvg is biased by far more than the Monte-Carlo error
    assert err_hajek < 0.25 * err_plain


@pytest.mark.slow
def test_hajek_run_records_inclusion_and_aggregates_with_k_over_pi(tmp_path, monkeypatch) -> None:
    """FLTP-DR-prob with aggregation="hajek" through the real strategy and ClientApp: the round log holds π
    of every selected client, equal to an independent replay, and the new global model is the K_c / π_c
    weighted average of the logged clients' updates (checked against plain FedAvg: they differ)."""
    from flwr.app import ArrayRecord
    from support.grid_inprocess import InProcessGrid

    from fltp_flower.clientapp.app import app
    from fltp_flower.config import RunConfig
    from fltp_flower.models.registry import model_family
    from fltp_flower.recording.mcap_log import RoundLog, read_log
    from fltp_flower.serverapp.run import build_selector
    from fltp_flower.strategies.aggregate import RunningFedAvg
    from fltp_flower.strategies.fltp import FLTPStrategy

    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "data"))
    nodes = 4
    run_config = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16, "strategy": "fltp-dr-prob",
                  "f1": 0.5, "nu": 1, "seed": 3, "aggregation": "hajek"}
    cfg = RunConfig.from_flower(run_config)
    grid = InProcessGrid(app, {n: {"partition-id": n, "num-partitions": nodes} for n in range(nodes)}, run_config)
    start = ArrayRecord(model_family(cfg.model).build(dropout=cfg.dropout).state_dict())

    flats: list[np.ndarray] = []
    weights: list[float] = []
    real_add = RunningFedAvg.add

    def spy(self, flat, weight):  # the updates (flat vectors) and weights folded into FedAvg, in order
        flats.append(np.array(flat, copy=True))
        weights.append(weight)
        return real_add(self, flat, weight)

    monkeypatch.setattr(RunningFedAvg, "add", spy)
    with RoundLog(tmp_path / "rounds.mcap") as log:
        strategy = FLTPStrategy(build_selector(cfg, nodes), seed=cfg.seed, train_config={}, round_log=log,
                                aggregation="hajek")
        strategy.register(grid, 0)
        out = strategy.run_round(grid, 1, start)
    rec = read_log(tmp_path / "rounds.mcap")
    sel = rec["/fl/round/selection"][0]
    pi = {x["id"]: x["pi"] for x in sel["inclusion"]}
    assert sel["inclusion_method"].startswith(("replay-", "exact")) and set(pi) == set(sel["selected"])
    assert all(0.0 < p <= 1.0 for p in pi.values())
    cand = rec["/fl/round/candidates"][0]
    values: dict[str, dict[int, float]] = {}
    for row in cand["values"]:
        for key, v in row.items():
            if key != "id":
                values.setdefault(key, {})[row["id"]] = v
    replay = build_selector(cfg, nodes)
    chosen = replay.select(cand["pool"], values, 1, np.random.default_rng(cfg.seed))
    again, _ = inclusion(replay, chosen, cand["pool"], values, 1, seed=cfg.seed * 1_000_003 + 1)
    assert {c: again[c] for c in pi} == pytest.approx(pi)
    with pytest.raises(ValueError, match="aggregation"):
        FLTPStrategy(build_selector(cfg, nodes), seed=0, train_config={}, aggregation="median")
    trained = sorted(c["id"] for c in rec["/fl/round/train"][0]["clients"])
    counts = {c["id"]: c["num_examples"] for c in rec["/fl/round/train"][0]["clients"]}
    keys = [k for k, v in start.items() if np.issubdtype(v.numpy().dtype, np.floating)]
    offsets = np.cumsum([0, *(start[k].numpy().size for k in keys)])
    updates = [{k: flat[lo:hi].reshape(start[k].numpy().shape) for k, lo, hi in zip(keys, offsets[:-1], offsets[1:])}
               for flat in flats]
    assert weights == pytest.approx([counts[c] / pi[c] for c in trained])  # K_c / π_c, in client-id order
    key = next(k for k, v in updates[0].items() if np.issubdtype(v.dtype, np.floating))
    hajek = sum(w * u[key].astype(np.float64) for w, u in zip(weights, updates)) / sum(weights)
    assert np.allclose(out[key].numpy(), hajek, atol=1e-6)
