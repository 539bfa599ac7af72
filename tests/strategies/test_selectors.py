"""Every selector against hand-worked cases (SPEC §4): exact ids and rules, ties by id, fall-backs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fltp_flower.strategies.selectors import (
    FLTP_AU,
    FLTP_NLL,
    DRDeterministic,
    DRProbabilistic,
    HighLoss,
    HighRankRandom,
    OortUtility,
    PowerOfChoice,
    Random,
    StaleValueCache,
    make_selector,
    num_candidates,
    num_selected,
)

IDS = list(range(6))
# 6 clients: κ̄ ranks 1 > 4 > 2 > 3 > 0 > 5; losses rank 0 > 2 > 3 > 5 > 4 > 1
KAPPA = {0: 1.0, 1: 5.0, 2: 3.0, 3: 2.0, 4: 4.0, 5: 0.0}
LOSS = {0: 9.0, 1: 1.0, 2: 8.0, 3: 7.0, 4: 2.0, 5: 3.0}
VALUES = {"kappa": KAPPA, "loss": LOSS}


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def test_k1_k2_formulas() -> None:
    assert num_selected(0.1, 100) == 10
    assert num_selected(0.1, 5) == 1  # max(1, floor(0.5))
    assert num_selected(0.3, 10) == 3
    assert num_selected(0.29, 100) == 29  # 0.29 * 100 = 28.999999999999996 in floating point
    assert num_candidates(0.1, 0.15, 100) == 15
    assert num_candidates(0.1, 0.15, 5) == 1  # max(k1 = 1, floor(0.75) = 0)
    with pytest.raises(ValueError, match="f2 >= f1"):
        num_candidates(0.3, 0.15, 100)
    with pytest.raises(ValueError):
        num_selected(0.0, 10)


def test_fltp_dr_deterministic_hand_worked() -> None:
    sel = DRDeterministic(k1=3, nu=1).select(IDS, VALUES, 1, rng())
    assert sel.clients == (1, 0, 2)
    assert sel.rule == {1: "top-complexity", 0: "top-loss", 2: "top-loss"}
    sel = DRDeterministic(k1=3, nu=2).select(IDS, VALUES, 1, rng())
    assert sel.clients == (1, 4, 0)
    sel = DRDeterministic(k1=3, nu=3).select(IDS, VALUES, 1, rng())
    assert sel.clients == (1, 4, 2) and set(sel.rule.values()) == {"top-complexity"}
    assert sel.values["kappa"] == KAPPA


def test_dr_loss_stage_skips_the_complexity_picks() -> None:
    loss = {**LOSS, 1: 100.0}  # the top-κ client also has the top loss
    sel = DRDeterministic(k1=3, nu=1).select(IDS, {"kappa": KAPPA, "loss": loss}, 2, rng())
    assert sel.clients == (1, 0, 2)


def test_high_loss_is_dr_with_nu_zero_and_ties_by_id() -> None:
    sel = HighLoss(k1=3).select(IDS, VALUES, 1, rng())
    assert sel.clients == (0, 2, 3) and set(sel.rule.values()) == {"top-loss"}
    tied = {0: 1.0, 1: 5.0, 2: 5.0, 3: 5.0, 4: 0.0, 5: 5.0}
    assert HighLoss(k1=2).select(IDS, {"loss": tied}, 1, rng()).clients == (1, 2)
    kappa_tie = {**KAPPA, 4: 5.0}  # clients 1 and 4 tie on κ̄
    assert DRDeterministic(k1=2, nu=1).select(IDS, {"kappa": kappa_tie, "loss": LOSS}, 1, rng()).clients == (
        1,
        0,
    )


def test_dr_queries_every_client_each_round_but_not_when_nu_is_k1() -> None:
    assert DRDeterministic(k1=3, nu=1).query([5, 3, 1], {}, 1, rng()).clients == (1, 3, 5)
    assert DRDeterministic(k1=3, nu=1).query(IDS, {}, 1, rng()).keys == ("loss",)
    assert DRDeterministic(k1=3, nu=3).query(IDS, {}, 4, rng()) is None
    assert HighRankRandom(k1=3, nu=1).query(IDS, {}, 4, rng()) is None


def test_dr_fills_uniformly_when_losses_are_missing() -> None:
    sel = DRDeterministic(k1=3, nu=1).select(
        IDS, {"kappa": KAPPA, "loss": {0: 9.0, 3: float("nan")}}, 2, rng()
    )
    assert sel.clients[:2] == (1, 0)
    assert sel.rule[sel.clients[2]] == "fill-uniform" and sel.clients[2] in {2, 3, 4, 5}


def test_high_rank_random() -> None:
    sel = HighRankRandom(k1=3, nu=1).select(IDS, VALUES, 3, rng())
    assert sel.clients[0] == 1 and sel.rule[1] == "top-complexity"
    assert [sel.rule[c] for c in sel.clients[1:]] == ["uniform", "uniform"]
    assert len(set(sel.clients)) == 3


def test_nll_and_au_round_one_is_uniform_without_query() -> None:
    for cls in (FLTP_NLL, FLTP_AU):
        policy = cls(k1=2, k2=4)
        assert policy.query(IDS, {}, 1, rng()) is None
        sel = policy.select(IDS, {}, 1, rng())
        assert len(sel.clients) == 2 and set(sel.rule.values()) == {"uniform"}


def test_nll_and_au_candidate_pool_is_k2_uniform() -> None:
    query = FLTP_NLL(k1=2, k2=4).query(range(10), {}, 2, rng(3))
    assert query.keys == ("nll",) and len(set(query.clients)) == 4 and set(query.clients) <= set(range(10))
    assert list(query.clients) == sorted(query.clients)
    assert FLTP_AU(k1=2, k2=4).query(range(10), {}, 2, rng(3)).keys == ("au",)
    with pytest.raises(ValueError, match="k2 >= k1"):
        FLTP_NLL(k1=3, k2=2)


def test_nll_top_k_with_ties() -> None:
    nll = {3: 0.5, 1: 2.0, 5: 2.0, 0: 1.0}
    sel = FLTP_NLL(k1=2, k2=4).select(IDS, {"nll": nll}, 2, rng())
    assert sel.clients == (1, 5) and sel.rule == {1: "top-nll", 5: "top-nll"}
    assert FLTP_NLL(k1=3, k2=4).select(IDS, {"nll": nll}, 2, rng()).clients == (1, 5, 0)


def test_au_median_rule_even_pool() -> None:
    au = {0: 1.0, 1: 2.0, 2: 3.0, 3: 4.0}  # m = 2.5; distances 1.5, 0.5, 0.5, 1.5
    assert FLTP_AU(k1=2, k2=4).select(IDS, {"au": au}, 2, rng()).clients == (1, 2)
    sel = FLTP_AU(k1=3, k2=4).select(IDS, {"au": au}, 2, rng())
    assert sel.clients == (1, 2, 0) and set(sel.rule.values()) == {"median-au"}


def test_au_median_rule_odd_pool() -> None:
    au = {0: 10.0, 1: 1.0, 2: 4.0, 3: 6.0, 4: 5.0}  # m = 5; distances 5, 4, 1, 1, 0
    assert FLTP_AU(k1=3, k2=5).select(IDS, {"au": au}, 2, rng()).clients == (4, 2, 3)
    assert FLTP_AU(k1=1, k2=5).select(IDS, {"au": au}, 2, rng()).clients == (4,)


def test_nll_fills_when_candidates_did_not_reply() -> None:
    sel = FLTP_NLL(k1=3, k2=4).select(IDS, {"nll": {4: 1.0}}, 2, rng())
    assert sel.clients[0] == 4
    assert [sel.rule[c] for c in sel.clients[1:]] == ["fill-uniform", "fill-uniform"]


def test_random_selects_k1_distinct_uniformly() -> None:
    counts = np.zeros(6)
    generator = rng(7)
    for _ in range(3000):
        sel = Random(k1=2).select(IDS, {}, 1, generator)
        assert len(set(sel.clients)) == 2 and set(sel.rule.values()) == {"uniform"}
        counts[list(sel.clients)] += 1
    assert np.allclose(counts / 3000, 2 / 6, atol=0.03)


def test_fewer_available_than_k1_selects_all() -> None:
    assert sorted(Random(k1=5).select([4, 2], {}, 1, rng()).clients) == [2, 4]
    with pytest.raises(ValueError):
        Random(k1=2).select([], {}, 1, rng())
    with pytest.raises(ValueError, match="nu"):
        DRDeterministic(k1=3, nu=4)


# --- probabilistic DR ---------------------------------------------------------------------------------


def test_dr_prob_fallback_when_std_is_zero() -> None:
    flat = {c: 2.0 for c in IDS}  # zero std -> all z = 0 -> no positive κ weight
    sel = DRProbabilistic(k1=3, nu=1).select(IDS, {"kappa": flat, "loss": {**flat, 5: 10.0}}, 1, rng())
    rules = [sel.rule[c] for c in sel.clients]
    assert rules[0] == "fill-uniform"
    assert sel.values["z-kappa"] == {c: 0.0 for c in IDS}
    # loss: only client 5 has a positive z; if it was not already filled in, it is taken, then a fill
    if sel.clients[0] != 5:
        assert sel.clients[1] == 5 and rules[1:] == ["prob-loss", "fill-uniform"]


def test_dr_prob_fallback_when_too_few_positive() -> None:
    kappa = {0: 0.0, 1: 0.0, 2: 0.0, 3: 0.0, 4: 10.0, 5: 0.0}  # only client 4 above the mean
    # loss z over ALL clients: mean 25, positive for 4 (removed in stage 1) and 0; client 1 (20) is below.
    # (z over the remaining clients only would make 1 positive too and draw {0, 1}.)
    loss = {4: 100.0, 0: 30.0, 1: 20.0, 2: 0.0, 3: 0.0, 5: 0.0}
    for seed in range(20):
        sel = DRProbabilistic(k1=3, nu=1).select(IDS, {"kappa": kappa, "loss": loss}, 1, rng(seed))
        assert sel.clients[:2] == (4, 0)
        assert sel.rule[4] == "prob-complexity" and sel.rule[0] == "prob-loss"
        assert sel.rule[sel.clients[2]] == "fill-uniform" and sel.clients[2] in {1, 2, 3, 5}
    for seed in range(20):  # ν = 2: client 4, one fill; then client 0 by loss unless the fill took it
        sel = DRProbabilistic(k1=3, nu=2).select(IDS, {"kappa": kappa, "loss": loss}, 1, rng(seed))
        rules = [sel.rule[c] for c in sel.clients]
        assert sel.clients[0] == 4 and rules[:2] == ["prob-complexity", "fill-uniform"]
        if sel.clients[1] == 0:
            assert rules[2] == "fill-uniform" and sel.clients[2] in {1, 2, 3, 5}
        else:
            assert sel.clients[2] == 0 and rules[2] == "prob-loss"


def _chi_square(counts: dict[int, int], probs: dict[int, float], draws: int) -> float:
    assert set(counts) <= set(probs), f"drawn outside the support: {set(counts) - set(probs)}"
    return sum((counts.get(c, 0) - draws * p) ** 2 / (draws * p) for c, p in probs.items())


def test_dr_prob_complexity_draw_frequencies() -> None:
    # p ∝ max(z, 0) ∝ max(κ - mean, 0) (std cancels): mean 4 -> weights 3: 2, 4: 3, 5: 4
    kappa = {0: 0.0, 1: 1.0, 2: 2.0, 3: 6.0, 4: 7.0, 5: 8.0}
    policy, generator, draws = DRProbabilistic(k1=1, nu=1), rng(123), 9000
    counts: dict[int, int] = {}
    for _ in range(draws):
        (c,) = policy.select(IDS, {"kappa": kappa}, 1, generator).clients
        counts[c] = counts.get(c, 0) + 1
    assert _chi_square(counts, {3: 2 / 9, 4: 3 / 9, 5: 4 / 9}, draws) < 13.8  # chi2(2 df), p = 0.001


def test_dr_prob_loss_draw_renormalised_over_the_rest() -> None:
    kappa = {0: 0.0, 1: 0.0, 2: 0.0, 3: 0.0, 4: 0.0, 5: 10.0}  # stage 1 always takes client 5
    loss = {0: 0.0, 1: 0.0, 2: 0.0, 3: 4.0, 4: 6.0, 5: 8.0}  # mean 3: weights 3: 1, 4: 3, 5: 5 (5 is taken)
    policy, generator, draws = DRProbabilistic(k1=2, nu=1), rng(321), 8000
    counts: dict[int, int] = {}
    for _ in range(draws):
        sel = policy.select(IDS, {"kappa": kappa, "loss": loss}, 1, generator)
        assert sel.clients[0] == 5
        counts[sel.clients[1]] = counts.get(sel.clients[1], 0) + 1
    assert _chi_square(counts, {3: 0.25, 4: 0.75}, draws) < 10.8  # chi2(1 df), p = 0.001


# --- stale-loss reuse ---------------------------------------------------------------------------------


def test_stale_value_cache() -> None:
    cache = StaleValueCache(max_staleness=2)
    assert cache.due([2, 0, 1], 1) == [0, 1, 2]
    cache.update(1, {0: 1.0, 1: 2.0, 2: float("nan")})
    assert cache.due([0, 1, 2], 2) == [2]
    assert cache.due([0, 1, 2], 3) == [2]
    assert cache.due([0, 1, 2], 4) == [0, 1, 2]  # 4 - 1 > 2
    assert cache.due([0, 1, 2], 2, required=[1]) == [1, 2]
    cache.update(3, {1: 5.0})
    assert cache.values([1, 0, 7]) == {0: 1.0, 1: 5.0}
    assert cache.age(0, 3) == 2 and cache.age(7, 3) is None
    clone = StaleValueCache(0)
    clone.load_state_dict(cache.state_dict())
    assert clone.values([0, 1]) == cache.values([0, 1]) and clone.due([0, 1, 2], 4) == cache.due([0, 1, 2], 4)
    assert StaleValueCache(0).due([0], 1) == [0]
    with pytest.raises(ValueError):
        StaleValueCache(-1)


def test_dr_with_stale_losses() -> None:
    policy = HighLoss(k1=2, max_staleness=3)
    assert policy.query(IDS, {}, 1, rng()).clients == tuple(IDS)
    assert policy.select(IDS, {"loss": LOSS}, 1, rng()).clients == (0, 2)
    # round 2: only the clients trained in round 1 are re-queried; the rest reuse round-1 losses
    assert policy.query(IDS, {}, 2, rng()).clients == (0, 2)
    sel = policy.select(IDS, {"loss": {0: 0.5, 2: 0.1}}, 2, rng())
    assert sel.clients == (3, 5)  # 7 and 3 from round 1 beat the fresh 0.5 and 0.1
    assert sel.values["loss-age"][3] == 1.0 and sel.values["loss-age"][0] == 0.0
    assert policy.query(IDS, {}, 5, rng()).clients == (1, 3, 4, 5)  # reported in round 1: 5 - 1 > 3


# --- Power-of-Choice ----------------------------------------------------------------------------------


def test_power_of_choice_selects_top_loss_candidates() -> None:
    policy = PowerOfChoice(k1=2, d=4)
    sel = policy.select(IDS, {"loss": {1: 3.0, 2: 1.0, 4: 3.0, 5: 9.0}}, 1, rng())
    assert sel.clients == (5, 1) and set(sel.rule.values()) == {"power-of-choice"}
    with pytest.raises(ValueError, match="d >= k1"):
        PowerOfChoice(k1=3, d=2)


def test_power_of_choice_candidates_proportional_to_data_size() -> None:
    sizes = {0: 10, 1: 20, 2: 30, 3: 40}
    policy, generator, draws = PowerOfChoice(k1=1, d=1), rng(5), 8000
    counts: dict[int, int] = {}
    for _ in range(draws):
        (c,) = policy.query([3, 1, 2, 0], {"num-examples": sizes}, 1, generator).clients
        counts[c] = counts.get(c, 0) + 1
    assert _chi_square(counts, {c: s / 100 for c, s in sizes.items()}, draws) < 16.3  # chi2(3 df), p = 0.001
    query = PowerOfChoice(k1=2, d=3).query(IDS, {}, 1, rng())  # sizes unknown -> uniform
    assert query.keys == ("loss",) and len(set(query.clients)) == 3


# --- Oort ---------------------------------------------------------------------------------------------


def _oort_after_round_one(**params: float) -> OortUtility:
    policy = OortUtility(k1=4, exploration_factor=0.5, exploration_decay=1.0, min_exploration=0.5, **params)
    policy.observe(1, {"loss": {0: 1.0, 1: 2.0, 2: 3.0, 3: 10.0}, "num-examples": {c: 10 for c in range(4)}})
    return policy


def test_oort_round_one_explores_only() -> None:
    sel = OortUtility(k1=3).select(range(8), {}, 1, rng())
    assert len(sel.clients) == 3 and set(sel.rule.values()) == {"oort-explore"}


def test_oort_exploit_explore_split() -> None:
    policy = _oort_after_round_one()
    assert policy.query(range(8), {}, 2, rng()) is None
    bonus = math.sqrt(0.1 * math.log(2) / 1)
    assert policy.scores([0, 3], 2) == pytest.approx({0: 10 + bonus, 3: 100 + bonus})
    # n_exploit = max(ceil(0.5 * 4), 4 - 4 unexplored) = 2; cut-off 0.95 * score(2) leaves only {3, 2}
    sel = policy.select(range(8), {}, 2, rng())
    exploited = {c for c, r in sel.rule.items() if r == "oort-exploit"}
    explored = {c for c, r in sel.rule.items() if r == "oort-explore"}
    assert exploited == {2, 3} and len(explored) == 2 and explored <= {4, 5, 6, 7}
    # a loose cut-off admits client 1 (score 20 + bonus >= 0.5 * (30 + bonus)); the draw picks 2 of {1, 2, 3}
    loose = _oort_after_round_one(cut_off=0.5)
    seen = set()
    for seed in range(30):
        sel = loose.select(range(8), {}, 2, rng(seed))
        chosen = {c for c, r in sel.rule.items() if r == "oort-exploit"}
        assert len(chosen) == 2 and chosen <= {1, 2, 3}
        seen |= chosen
    assert seen == {1, 2, 3}


def test_oort_exploits_more_when_few_unexplored() -> None:
    policy = _oort_after_round_one()
    sel = policy.select(range(5), {}, 2, rng())  # 1 unexplored -> n_exploit = max(2, 4 - 1) = 3
    assert sum(r == "oort-exploit" for r in sel.rule.values()) == 3 and sel.rule[4] == "oort-explore"


def test_oort_exploit_count_has_no_floating_point_off_by_one() -> None:
    policy = OortUtility(k1=10, exploration_factor=0.7, exploration_decay=1.0, min_exploration=0.7)
    policy.observe(1, {"loss": {c: 1.0 + c for c in range(5)}, "num-examples": {c: 1 for c in range(5)}})
    sel = policy.select(range(20), {}, 2, rng())  # (1 - 0.7) * 10 = 3.0000000000000004 -> 3, not 4
    assert sum(r == "oort-exploit" for r in sel.rule.values()) == 3


def test_oort_staleness_bonus_and_decay() -> None:
    policy = OortUtility(k1=1)
    policy.observe(1, {"loss": {0: 1.0}, "num-examples": {0: 5}})
    policy.observe(5, {"loss": {1: 1.0}, "num-examples": {1: 5}})
    scores = policy.scores([0, 1], 6)
    assert scores[0] == pytest.approx(5 + math.sqrt(0.1 * math.log(6) / 1))
    assert scores[1] == pytest.approx(5 + math.sqrt(0.1 * math.log(6) / 5))
    assert policy.exploration(1) == pytest.approx(0.9)
    assert policy.exploration(3) == pytest.approx(0.9 * 0.98**2)
    assert policy.exploration(500) == pytest.approx(0.3)


def test_oort_utility_from_squared_losses_and_blacklist() -> None:
    policy = OortUtility(k1=2, blacklist_num=1)
    policy.observe(1, {"loss": {0: 1.0}, "num-examples": {0: 4}, "loss-sq": {0: 9.0}})
    assert policy.utility[0] == pytest.approx(4 * 3.0)
    sel = policy.select(range(3), {}, 2, rng())  # client 0 blacklisted: never exploited
    assert "oort-exploit" not in sel.rule.values()
    clone = OortUtility(k1=2, blacklist_num=1)
    clone.load_state_dict(policy.state_dict())
    assert clone.select(range(3), {}, 2, rng(9)) == policy.select(range(3), {}, 2, rng(9))


def test_oort_negative_utilities_exploit_by_rank() -> None:
    policy = OortUtility(k1=2, exploration_factor=0.0, min_exploration=0.0)
    policy.observe(1, {"loss": {0: -3.0, 1: -1.0, 2: -2.0}, "num-examples": {c: 1 for c in range(3)}})
    assert policy.select(range(3), {}, 2, rng()).clients == (1, 2)


# --- registry -----------------------------------------------------------------------------------------


def test_make_selector_registry() -> None:
    names = [
        "fltp",
        "fltp-nll",
        "fltp-au",
        "fltp-dr",
        "fltp-dr-prob",
        "high-loss",
        "high-rank-random",
        "power-of-choice",
        "oort",
    ]
    params = {
        "fltp-nll": {"k2": 4},
        "fltp-au": {"k2": 4},
        "fltp-dr": {"nu": 1},
        "fltp-dr-prob": {"nu": 1},
        "high-rank-random": {"nu": 1},
        "power-of-choice": {"d": 4},
    }
    for name in names:
        assert make_selector(name, k1=2, **params.get(name, {})).name == name
    nll = make_selector("fltp-nll", num_clients=100, f1=0.1, f2=0.3)
    assert (nll.k1, nll.k2) == (10, 30)
    with pytest.raises(ValueError, match="unknown selector"):
        make_selector("nope", k1=1)
    with pytest.raises(ValueError, match="bad parameters"):
        make_selector("fltp-dr", k1=2)
