"""Property tests: every selector, driven through the common protocol, returns exactly min(k1, |pool|)
distinct available clients with one rule each; results depend only on (inputs, seed), never on input order;
the deterministic rules are true top-k / median-k."""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fltp_flower.strategies.selectors import SELECTORS, BaseSelector, Selection, make_selector
from fltp_flower.strategies.selectors.base import weighted_draw, zscores

RULES = {
    "uniform",
    "top-nll",
    "median-au",
    "top-complexity",
    "top-loss",
    "prob-complexity",
    "prob-loss",
    "fill-uniform",
    "power-of-choice",
    "oort-exploit",
    "oort-explore",
}
NAMES = sorted(set(SELECTORS) - {"random"})
VALUE = st.one_of(st.integers(0, 4).map(float), st.floats(-50, 50, allow_nan=False))


@st.composite
def scenarios(draw: st.DrawFn) -> dict[str, Any]:
    ids = draw(st.lists(st.integers(0, 300), min_size=1, max_size=20, unique=True))
    available = draw(st.lists(st.sampled_from(ids), min_size=1, max_size=len(ids), unique=True))
    k1 = draw(st.integers(1, len(ids)))
    per_client = {key: {c: draw(VALUE) for c in ids} for key in ("kappa", "loss", "nll", "au")}
    per_client["num-examples"] = {c: float(draw(st.integers(1, 100))) for c in ids}
    return {
        "ids": ids,
        "available": available,
        "k1": k1,
        "values": per_client,
        "nu": draw(st.integers(0, k1)),
        "k2": draw(st.integers(k1, len(ids))),
        "d": draw(st.integers(k1, len(ids))),
        "round": draw(st.integers(1, 4)),
        "seed": draw(st.integers(0, 2**32 - 1)),
        "failed": set(draw(st.lists(st.sampled_from(ids), max_size=3))),
    }


def build(name: str, sc: dict[str, Any]) -> BaseSelector:
    params: dict[str, Any] = {"k1": sc["k1"]}
    if name in ("fltp-nll", "fltp-au"):
        params["k2"] = sc["k2"]
    if name in ("fltp-dr", "fltp-dr-prob", "high-rank-random"):
        params["nu"] = sc["nu"]
    if name == "power-of-choice":
        params["d"] = sc["d"]
    return make_selector(name, **params)


def drive(name: str, sc: dict[str, Any], available: list[int], order: list[int]) -> list[Any]:
    """Rounds 1..sc["round"] through query -> replies -> select -> observe; dicts built in `order`."""
    policy, rng = build(name, sc), np.random.default_rng(sc["seed"])
    static = {k: {c: sc["values"][k][c] for c in order} for k in policy.requires_static}
    trace: list[Any] = []
    for r in range(1, sc["round"] + 1):
        query = policy.query(available, static, r, rng)
        replies = dict(static)
        if query is not None:
            asked = [c for c in order if c in set(query.clients) and c not in sc["failed"]]
            replies.update({k: {c: sc["values"][k][c] + r for c in asked} for k in query.keys})
        sel = policy.select(available, replies, r, rng)
        policy.observe(
            r,
            {
                "loss": {c: sc["values"]["loss"][c] for c in sel.clients},
                "num-examples": {c: sc["values"]["num-examples"][c] for c in sel.clients},
            },
        )
        trace.append((query, sel))
    return trace


def check(sel: Selection, available: list[int], k1: int) -> None:
    assert len(sel.clients) == min(k1, len(available))
    assert len(set(sel.clients)) == len(sel.clients)
    assert set(sel.clients) <= set(available)
    assert set(sel.rule) == set(sel.clients) and set(sel.rule.values()) <= RULES
    assert sel.pool == tuple(sorted(available))


@settings(max_examples=40, deadline=None)
@given(sc=scenarios(), name=st.sampled_from(NAMES))
def test_selection_is_valid_and_reproducible(sc: dict[str, Any], name: str) -> None:
    trace = drive(name, sc, sc["available"], sc["ids"])
    for query, sel in trace:
        check(sel, sc["available"], sc["k1"])
        if query is not None:
            assert list(query.clients) == sorted(set(query.clients)) and set(query.clients) <= set(
                sc["available"]
            )
    assert drive(name, sc, sc["available"], sc["ids"]) == trace


@settings(max_examples=40, deadline=None)
@given(sc=scenarios(), name=st.sampled_from(NAMES), perm_seed=st.integers(0, 1000))
def test_invariant_to_input_order(sc: dict[str, Any], name: str, perm_seed: int) -> None:
    perm = np.random.default_rng(perm_seed)
    shuffled_available = [sc["available"][i] for i in perm.permutation(len(sc["available"]))]
    shuffled_order = [sc["ids"][i] for i in perm.permutation(len(sc["ids"]))]
    assert drive(name, sc, shuffled_available, shuffled_order) == drive(name, sc, sc["available"], sc["ids"])


def _key(score: float, client: int) -> tuple[float, int]:
    return (-score, client)  # smaller = better: larger score, then lower id


@settings(max_examples=60, deadline=None)
@given(sc=scenarios(), seed2=st.integers(0, 1000))
def test_deterministic_dr_is_top_nu_then_top_loss(sc: dict[str, Any], seed2: int) -> None:
    kappa, loss, pool = sc["values"]["kappa"], sc["values"]["loss"], sc["available"]
    values = {"kappa": kappa, "loss": loss}
    policy = make_selector("fltp-dr", k1=sc["k1"], nu=sc["nu"])
    sel = policy.select(pool, values, 1, np.random.default_rng(sc["seed"]))
    assert sel == policy.select(pool, values, 1, np.random.default_rng(seed2))  # no randomness used
    by_kappa = [c for c in sel.clients if sel.rule[c] == "top-complexity"]
    by_loss = [c for c in sel.clients if sel.rule[c] == "top-loss"]
    assert len(by_kappa) == min(sc["nu"], len(pool)) and len(by_kappa) + len(by_loss) == len(sel.clients)
    others = [c for c in pool if c not in by_kappa]
    assert all(_key(kappa[a], a) < _key(kappa[b], b) for a in by_kappa for b in others)
    unselected = [c for c in pool if c not in sel.clients]
    assert all(_key(loss[a], a) < _key(loss[b], b) for a in by_loss for b in unselected)


@settings(max_examples=60, deadline=None)
@given(sc=scenarios(), seed2=st.integers(0, 1000))
def test_nll_and_au_rules_rank_the_candidates(sc: dict[str, Any], seed2: int) -> None:
    pool = sc["available"]
    if len(pool) < sc["k1"]:
        return
    for name, key in (("fltp-nll", "nll"), ("fltp-au", "au")):
        candidates = {c: sc["values"][key][c] for c in pool[: max(sc["k1"], len(pool) // 2)]}
        policy = make_selector(name, k1=sc["k1"], k2=sc["k1"])
        sel = policy.select(pool, {key: candidates}, 2, np.random.default_rng(sc["seed"]))
        assert sel == policy.select(pool, {key: candidates}, 2, np.random.default_rng(seed2))
        assert set(sel.clients) <= set(candidates)
        rest = [c for c in candidates if c not in sel.clients]
        if key == "nll":
            score = candidates
        else:
            m = float(np.median(list(candidates.values())))
            score = {c: -abs(v - m) for c, v in candidates.items()}
        assert all(_key(score[a], a) < _key(score[b], b) for a in sel.clients for b in rest)


@settings(max_examples=60, deadline=None)
@given(
    weights=st.lists(st.one_of(st.just(0.0), st.floats(0.01, 100)), min_size=1, max_size=12),
    seed=st.integers(0, 1000),
    data=st.data(),
)
def test_weighted_draw_only_draws_positive_weights(
    weights: list[float], seed: int, data: st.DataObject
) -> None:
    positive = sum(w > 0 for w in weights)
    n = data.draw(st.integers(0, positive))
    drawn = weighted_draw(list(range(len(weights))), dict(enumerate(weights)), n, np.random.default_rng(seed))
    assert len(drawn) == n == len(set(drawn)) and all(weights[c] > 0 for c in drawn)


@given(values=st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=15))
def test_zscores_standardise_or_vanish(values: list[float]) -> None:
    z = np.array(list(zscores(dict(enumerate(values))).values()))
    if max(values) == min(values):
        assert np.all(z == 0.0)
    elif np.std(values) > 1e-6:
        assert abs(z.mean()) < 1e-6 and abs(z.std() - 1.0) < 1e-6
