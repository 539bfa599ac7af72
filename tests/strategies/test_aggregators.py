"""Building Flower's aggregators from the run config and feeding them FLTP's validated updates
(fltp_flower/strategies/aggregators.py): the maths is Flower's, so these tests check what this module adds —
parsing, refusals, that the updates and weights arrive as given, the seeded DP noise, the accountant, resume."""

from __future__ import annotations

import numpy as np
import pytest
from flwr.app import ConfigRecord
from flwr.serverapp.exception import PrivacyBudgetExhausted
from flwr.serverapp.strategy import (
    DifferentialPrivacyClientSideFixedClipping,
    DifferentialPrivacyServerSideFixedClipping,
    FedAdam,
    FedMedian,
    FedProx,
    FedTrimmedAvg,
)
from flwr.supercore.task_identity import TaskIdentity

from fltp_flower.strategies import aggregators as A
from fltp_flower.strategies.fltp import FLTPStrategy
from fltp_flower.strategies.selectors import Random


@pytest.fixture(autouse=True)
def server_identity(monkeypatch: pytest.MonkeyPatch) -> None:
    """Flower's Message needs the run's identity, which its ServerApp runtime sets before `main`."""
    for key, value in {"_task_id": 1, "_run_id": 1, "_node_id": 0}.items():
        monkeypatch.setattr(TaskIdentity, key, value)


def _updates(n: int = 5, seed: int = 0) -> tuple[dict[str, np.ndarray], list[dict[str, np.ndarray]]]:
    rng = np.random.default_rng(seed)
    ref = {"w": rng.normal(size=(4, 3)).astype(np.float32), "b": rng.normal(size=3).astype(np.float32)}
    return ref, [{k: (v + rng.normal(scale=0.1, size=v.shape)).astype(np.float32) for k, v in ref.items()}
                 for _ in range(n)]


def _run(strategy, ref, updates, weights, server_round: int = 1, seed: int = 11):
    A.configure(strategy, server_round, ref, ConfigRecord({}), list(range(1, len(updates) + 1)))
    return A.aggregate(strategy, server_round, updates, weights, seed)


def test_aggregator_args_are_python_literals_and_bad_items_are_named() -> None:
    assert A.parse_args(" beta=0.2, num_malicious_nodes=1 ,name=x,") == {"beta": 0.2, "num_malicious_nodes": 1,
                                                                         "name": "x"}
    assert A.parse_args("") == {}
    with pytest.raises(ValueError, match="'beta' is not name=value"):
        A.parse_args("beta")
    with pytest.raises(ValueError, match="'1x=2' is not name=value"):
        A.parse_args("1x=2")


def test_make_aggregator_builds_flowers_classes_and_explains_mistakes() -> None:
    assert A.make_aggregator("fedavg") is None  # the built-in streaming FedAvg
    assert isinstance(A.make_aggregator("fedprox", {"proximal_mu": 0.1}), FedProx)
    assert isinstance(A.make_aggregator("fedadam"), FedAdam)
    with pytest.raises(ValueError, match="unknown aggregator 'fedsgd'; choose one of .*'krum'"):
        A.make_aggregator("fedsgd")
    with pytest.raises(ValueError, match="bad aggregator-args .*its parameters: .*'beta'"):
        A.make_aggregator("fedtrimmedavg", {"gamma": 0.1})
    with pytest.raises(ValueError, match="unknown dp 'local'"):
        A.make_aggregator("fedavg", dp="local")
    with pytest.raises(ValueError, match="dp server-fixed: .*clipping norm"):
        A.make_aggregator("fedavg", dp="server-fixed", clip_norm=0.0)
    server = A.make_aggregator("fedavg", dp="server-fixed", noise_multiplier=1.0, num_selected=3, num_clients=30)
    client = A.make_aggregator("fedprox", dp="client-fixed", noise_multiplier=1.0, num_selected=3, num_clients=30)
    assert isinstance(server, DifferentialPrivacyServerSideFixedClipping)
    assert isinstance(client, DifferentialPrivacyClientSideFixedClipping)
    assert isinstance(A.inner(client), FedProx) and client.accountant is not None
    assert A.privacy_problem(server) is None
    # FedAdam's step is a non-linear function of the noisy mean: DP noise but no accounted epsilon, and why
    adam = A.make_aggregator("fedadam", dp="server-fixed", noise_multiplier=1.0, num_selected=3)
    assert adam.accountant is None and "FedAdam transforms the noisy mean" in A.privacy_problem(adam)
    clip_only = A.make_aggregator("fedavg", dp="server-fixed", noise_multiplier=0.0, num_selected=3)
    assert clip_only.accountant is None and "no privacy guarantee" in A.privacy_problem(clip_only)


def test_hajek_weighting_is_refused_where_its_maths_does_not_apply() -> None:
    assert A.hajek_problem(None) is None and A.hajek_problem(FedAdam()) is None
    assert "FedMedian does not average with the sample weights" in A.hajek_problem(FedMedian())
    assert "Krum" in A.hajek_problem(A.make_aggregator("krum"))
    assert "equal weights" in A.hajek_problem(A.make_aggregator("fedavg", dp="server-fixed", num_selected=2))
    with pytest.raises(ValueError, match="'hajek' cannot be used with this aggregator: FedTrimmedAvg"):
        FLTPStrategy(Random(2), seed=0, train_config={}, aggregation="hajek", aggregator=FedTrimmedAvg())
    with pytest.raises(TypeError, match="not a Message-API FedAvg-family strategy"):
        FLTPStrategy(Random(2), seed=0, train_config={}, aggregator=object())  # type: ignore[arg-type]


def test_configure_adds_the_aggregators_keys_for_exactly_the_selected_clients() -> None:
    ref, _ = _updates()
    prox = A.make_aggregator("fedprox", {"proximal_mu": 0.3})
    assert A.configure(prox, 2, ref, ConfigRecord({"lr": 0.1}), [7, 9])["proximal-mu"] == 0.3
    client = A.make_aggregator("fedavg", dp="client-fixed", clip_norm=0.7, num_selected=2)
    sent = A.configure(client, 1, ref, ConfigRecord({"lr": 0.1}), [7, 9])
    assert sent["clipping_norm"] == 0.7 and sent["lr"] == 0.1
    with pytest.raises(ValueError, match="num_sampled_clients: 1 != 2"):  # calibrated for k1 = 2 clients
        A.configure(A.make_aggregator("fedavg", dp="server-fixed", noise_multiplier=1.0, num_selected=2,
                                      num_clients=9), 1, ref, ConfigRecord({}), [7])


def test_the_updates_and_weights_reach_flowers_maths_as_given() -> None:
    ref, updates = _updates()
    weights = [1.0, 2.0, 3.0, 4.0, 5.0]
    mean = _run(A.make_aggregator("fedavg", {"fraction_evaluate": 0.0}), ref, updates, weights)
    for k in ref:
        np.testing.assert_allclose(mean[k], np.average([u[k] for u in updates], axis=0, weights=weights),
                                   rtol=1e-6)
    median = _run(A.make_aggregator("fedmedian"), ref, updates, weights)
    for k in ref:
        np.testing.assert_allclose(median[k], np.median([u[k] for u in updates], axis=0), rtol=1e-6)


def test_dp_noise_is_seeded_and_leaves_numpys_global_generator_as_it_was() -> None:
    ref, updates = _updates()

    def noisy(seed: int):
        dp = A.make_aggregator("fedavg", dp="server-fixed", clip_norm=0.5, noise_multiplier=1.0, num_selected=5,
                               num_clients=20)
        return _run(dp, ref, updates, [1.0] * 5, seed=seed)

    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    a, b, c = noisy(1), noisy(1), noisy(2)
    assert np.array_equal(np.random.get_state()[1], before)
    np.testing.assert_array_equal(a["w"], b["w"])
    assert not np.allclose(a["w"], c["w"])
    with pytest.raises(ValueError, match="equal client weights"):  # the accounted mean must be unweighted
        _run(A.make_aggregator("fedavg", dp="server-fixed", noise_multiplier=1.0, num_selected=5, num_clients=20),
             ref, updates, [1.0, 2.0, 1.0, 1.0, 1.0])


def test_the_accountant_composes_rounds_resumes_and_stops_at_its_budget() -> None:
    ref, updates = _updates(3)

    def make(max_epsilon: float = 0.0):
        return A.make_aggregator("fedavg", dp="server-fixed", clip_norm=1.0, noise_multiplier=1.0, num_selected=3,
                                 num_clients=10, delta=1e-5, max_epsilon=max_epsilon)

    dp = make()
    eps = []
    for r in (1, 2, 3):
        _run(dp, ref, updates, [1.0] * 3, server_round=r)
        eps.append(A.privacy_spent(dp)["epsilon"])
    assert 0 < eps[0] < eps[1] < eps[2] and A.privacy_spent(dp)["releases"] == 3
    resumed = make()
    A.load_state_dict(resumed, A.state_dict(dp))
    assert A.privacy_spent(resumed)["epsilon"] == pytest.approx(eps[2])
    capped = make(max_epsilon=(eps[0] + eps[1]) / 2)
    _run(capped, ref, updates, [1.0] * 3, server_round=1)
    with pytest.raises(PrivacyBudgetExhausted):
        _run(capped, ref, updates, [1.0] * 3, server_round=2)
    assert A.describe(dp)["accountant"] == {"method": "rdp", "sampling": "no-amplification",
                                            "neighbouring": "add-or-remove-one", "delta": 1e-5, "population": 10,
                                            "max_epsilon": 0.0}


def test_server_optimiser_state_resumes_to_the_same_next_step() -> None:
    ref, updates = _updates()
    straight = A.make_aggregator("fedadam")
    first = _run(straight, ref, updates, [1.0] * 5, server_round=1)
    second = _run(straight, first, updates, [1.0] * 5, server_round=2)
    saved = A.make_aggregator("fedadam")
    _run(saved, ref, updates, [1.0] * 5, server_round=1)
    resumed = A.make_aggregator("fedadam")
    A.load_state_dict(resumed, A.state_dict(saved))
    again = _run(resumed, first, updates, [1.0] * 5, server_round=2)
    fresh = _run(A.make_aggregator("fedadam"), first, updates, [1.0] * 5, server_round=1)  # no moments
    for k in ref:
        np.testing.assert_allclose(again[k], second[k], rtol=1e-6)
    assert not np.allclose(fresh["w"], second["w"])
