"""The report-privacy pieces on their own (fltp_flower/report_privacy.py): clipping, the Laplace scale, seeded
noise, the public bounds, the ε ledger, and the server's checks of noisy or range-less reports."""

from __future__ import annotations

import numpy as np
import pytest

from fltp_flower import protocol as P
from fltp_flower import report_privacy as RP
from fltp_flower.config import RunConfig
from fltp_flower.data.complexity import FEATURE_NAMES, complexity
from fltp_flower.strategies import reports as R

NOISE = RP.ReportNoise(epsilon=0.5, loss_clip=4.0)


def test_a_report_is_clipped_then_noised_with_the_drawn_laplace_variate() -> None:
    for value, clipped in ((100.0, 10.0), (-3.0, 0.0), (2.5, 2.5)):
        got = RP.laplace_report(value, 0.0, 10.0, 2.0, np.random.default_rng(7))
        assert got == pytest.approx(clipped + np.random.default_rng(7).laplace(0.0, 10.0 / 2.0), abs=1e-12)


@pytest.mark.parametrize(("low", "high", "eps"), [(0.0, 4.0, 0.5), (0.0, 9.0, 10.0), (2.0, 3.0, 1.0)])
def test_the_laplace_scale_is_the_clipped_range_over_epsilon(low: float, high: float, eps: float) -> None:
    rng = np.random.default_rng(1)
    centre = (low + high) / 2
    noise = np.array([RP.laplace_report(centre, low, high, eps, rng) for _ in range(20_000)]) - centre
    scale = (high - low) / eps  # E|Laplace(b)| = b, std = b·√2
    assert np.abs(noise).mean() == pytest.approx(scale, rel=0.03)
    assert noise.std() == pytest.approx(scale * np.sqrt(2), rel=0.04)
    assert abs(np.median(noise)) < 0.05 * scale
    assert NOISE.scale(*NOISE.loss_range) == 4.0 / 0.5 and NOISE.scale(*RP.KAPPA_RANGE) == 9.0 / 0.5


def test_noise_is_reproducible_from_its_seed_and_differs_across_rounds_clients_queries_and_seeds() -> None:
    base = RP.noisy_loss(1.0, NOISE, seed=3, client_id=5, server_round=2, query=b"w")
    assert RP.noisy_loss(1.0, NOISE, seed=3, client_id=5, server_round=2, query=b"w") == base
    others = [RP.noisy_loss(1.0, NOISE, 3, 5, 3, b"w"), RP.noisy_loss(1.0, NOISE, 3, 6, 2, b"w"),
              RP.noisy_loss(1.0, NOISE, 3, 5, 2, b"v"), RP.noisy_loss(1.0, NOISE, 4, 5, 2, b"w")]
    assert len({base, *others}) == 5
    rounds = [RP.noisy_loss(1.0, NOISE, 3, 5, r) - 1.0 for r in range(1, 400)]
    assert abs(np.corrcoef(rounds[:-1], rounds[1:])[0, 1]) < 0.15  # independent from round to round
    kappa = RP.noisy_kappa(4.0, NOISE, 3, 5, b"c")
    assert RP.noisy_kappa(4.0, NOISE, 3, 5, b"c") == kappa != RP.noisy_kappa(4.0, NOISE, 3, 6, b"c")
    assert kappa != RP.noisy_loss(4.0, RP.ReportNoise(0.5, 9.0), 3, 5, 0, b"c")  # its own stream


def test_the_noise_seed_is_the_nodes_secret_when_given() -> None:
    assert RP.noise_seed({}, 11) == 11
    assert RP.noise_seed({"partition-id": 0, RP.NOISE_SEED_KEY: 987654321}, 11) == 987654321
    for bad in (-1, "abc", 1.5, True):
        with pytest.raises(ValueError, match="node-config noise-seed"):
            RP.noise_seed({RP.NOISE_SEED_KEY: bad}, 11)


def test_report_epsilon_and_loss_clip_are_parsed_with_clear_errors() -> None:
    assert RP.report_noise("", 10.0) is None and RP.report_noise(0, 10.0) is None
    assert RP.report_noise("0", 10.0) is None
    cfg = RunConfig.from_flower({"report-epsilon": 0.1, "loss-clip": 5, "norm": "public"})
    assert RP.report_noise(cfg.report_epsilon, cfg.loss_clip) == RP.ReportNoise(0.1, 5.0)
    for bad in ("-1", "abc", "inf", "nan"):
        with pytest.raises(ValueError, match="run-config report-epsilon"):
            RP.report_noise(bad, 10.0)
    with pytest.raises(ValueError, match="run-config loss-clip"):
        RP.report_noise("1", 0.0)
    with pytest.raises(ValueError, match="run-config norm"):
        RP.norm_mode("global")


def test_public_bounds_put_every_scene_complexity_in_zero_to_s() -> None:
    rng = np.random.default_rng(0)
    low, high = RP.PUBLIC_NORM.fmin, RP.PUBLIC_NORM.fmax
    scenes = rng.uniform(low - 0.5 * (high - low), high + 0.5 * (high - low), size=(2000, 4))  # half beyond
    clipped = RP.public_features(scenes)
    assert (clipped >= low).all() and (clipped <= high).all()
    inside = ((scenes >= low) & (scenes <= high)).all(axis=1)
    assert np.array_equal(clipped[inside], scenes[inside])  # only what lies beyond a bound moves
    kappa = complexity(clipped, RP.PUBLIC_NORM)
    assert kappa.min() >= 0.0 and kappa.max() <= RP.PUBLIC_NORM.s
    assert kappa.max() > 0.9 * RP.PUBLIC_NORM.s and kappa.min() < 0.1 * RP.PUBLIC_NORM.s
    for name, (lo, hi) in RP.PUBLIC_BOUNDS.items():  # the public bounds pass the server's own describe bounds
        assert R.FEATURE_BOUNDS[name][0] <= lo < hi <= R.FEATURE_BOUNDS[name][1], name
    assert tuple(RP.PUBLIC_BOUNDS) == FEATURE_NAMES


def test_the_ledger_composes_one_kappa_report_and_every_loss_report() -> None:
    ledger = RP.PrivacyLedger(NOISE)
    ledger.charge("kappa", [0, 1, 2])
    ledger.charge("kappa", [2])  # asked again under the same constants: the same answer, no new cost
    for _ in range(3):
        ledger.charge("loss", [0, 1])
    ledger.charge("loss", [0])
    rec = ledger.record(4, "public", [0])
    by_id = {c["id"]: c for c in rec["clients"]}
    assert by_id[0] == {"id": 0, "kappa_reports": 1, "loss_reports": 4, "epsilon": pytest.approx(0.5 * 5)}
    assert by_id[1]["epsilon"] == pytest.approx(0.5 * 4) and by_id[2]["epsilon"] == pytest.approx(0.5)
    assert rec["epsilon_total"] == pytest.approx(2.5) and rec["loss_reports_now"] == [0]
    assert rec["norm"] == "public" and rec["loss_range"] == [0.0, 4.0] and rec["kappa_range"] == [0.0, 9.0]
    again = RP.PrivacyLedger(NOISE)
    again.load_state_dict(ledger.state_dict())
    assert again.record(4, "public", [0]) == rec


def test_the_server_takes_public_bounds_for_a_describe_without_min_max() -> None:
    bare = {P.CLIENT_ID: 3, P.NUM_EXAMPLES: 40}
    with pytest.raises(R.ReportError, match="metrics lack 'feature-min'"):
        R.describe_reply(bare, None)
    d = R.describe_reply(bare, None, public=RP.PUBLIC_NORM)
    assert d.feature_min == RP.PUBLIC_NORM.fmin.tolist() and d.feature_max == RP.PUBLIC_NORM.fmax.tolist()
    sent = {**bare, P.FEATURE_MIN: [0.0, 2.0, 5.0, 3.0], P.FEATURE_MAX: [1.0, 9.0, 90.0, 30.0]}
    assert R.describe_reply(sent, None, public=RP.PUBLIC_NORM).feature_max == d.feature_max  # not kept
    assert R.kappa_interval(RP.PUBLIC_NORM, d.feature_min, d.feature_max) == (0.0, 9.0)


def test_noisy_reports_are_accepted_within_their_tail_and_refused_beyond() -> None:
    lo, hi = NOISE.accepted(*NOISE.loss_range)
    assert (lo, hi) == (-RP.NOISE_TAIL * 8.0, 4.0 + RP.NOISE_TAIL * 8.0)
    bounds = {"loss": (lo, hi)}
    assert R.values_reply({"loss": -300.0}, ["loss"], None, bounds) == {"loss": -300.0}
    with pytest.raises(R.ReportError, match="outside the bound"):
        R.values_reply({"loss": lo - 1.0}, ["loss"], None, bounds)
    with pytest.raises(R.ReportError, match="outside the bound"):
        R.values_reply({"loss": -3000.0}, ["loss"], None)  # without noise: LOSS_BOUNDS
    tail = NOISE.tail(*RP.KAPPA_RANGE)
    fmin, fmax = RP.PUBLIC_NORM.fmin.tolist(), RP.PUBLIC_NORM.fmax.tolist()
    assert R.kappa_mean(-tail * 0.99, RP.PUBLIC_NORM, fmin, fmax, noise_tail=tail) == -tail * 0.99
    with pytest.raises(R.ReportError, match="kappa-mean"):
        R.kappa_mean(-0.5, RP.PUBLIC_NORM, fmin, fmax)
