"""The checks of client reports (`strategies/reports.py`) on their own: every bound, both sides of it. The same
checks through the real strategy and ClientApp are in tests/deploy/test_reports_inprocess.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fltp_flower import protocol as P
from fltp_flower.data.complexity import NormConstants, complexity
from fltp_flower.strategies import reports as R

GOOD_MIN = [0.0, 2.4, 12.0, 5.0]
GOOD_MAX = [2.0, 17.0, 100.0, 101.0]


def _describe(**changes) -> dict:
    return {P.CLIENT_ID: 3, P.NUM_EXAMPLES: 40, P.FEATURE_MIN: list(GOOD_MIN), P.FEATURE_MAX: list(GOOD_MAX),
            **changes}


def test_an_honest_describe_passes() -> None:
    d = R.describe_reply(_describe(), {P.CITY: "PIT"}, {3: 40})
    assert (d.client_id, d.num_examples, d.feature_min, d.feature_max, d.city) == (3, 40, GOOD_MIN, GOOD_MAX, "PIT")


@pytest.mark.parametrize(("changes", "words"), [
    ({P.FEATURE_MAX: [2.0, 1e13, 100.0, 101.0]}, "feature-max of v 1e+13 outside the bound [0, 70]"),
    ({P.FEATURE_MAX: [2.0, 70.5, 100.0, 101.0]}, "outside the bound [0, 70]"),
    ({P.FEATURE_MIN: [0.0, -0.1, 12.0, 5.0]}, "feature-min of v -0.1 outside"),
    ({P.FEATURE_MAX: [5.0, 17.0, 100.0, 101.0]}, "feature-max of t 5 outside the bound [0, 4]"),
    ({P.FEATURE_MAX: [2.5, 17.0, 100.0, 101.0]}, "not a whole number"),
    ({P.FEATURE_MAX: [2.0, 17.0, 100.1, 101.0]}, "feature-max of d 100.1 outside the bound [0, 100]"),
    ({P.FEATURE_MIN: [0.0, 2.4, 12.0, 0.0]}, "feature-min of lambda 0 outside the bound [1, 1000]"),
    ({P.FEATURE_MAX: [2.0, 17.0, 100.0, 1001.0]}, "outside the bound [1, 1000]"),
    ({P.FEATURE_MIN: [0.0, 20.0, 12.0, 5.0]}, "feature v: min 20 > max 17"),
    ({P.FEATURE_MIN: [0.0, math.nan, 12.0, 5.0]}, "non-finite feature-min of v nan"),
    ({P.FEATURE_MAX: [2.0, math.inf, 100.0, 101.0]}, "non-finite feature-max of v inf"),
    ({P.FEATURE_MAX: [2.0, 17.0, 100.0]}, "must be 4 numbers"),
    ({P.FEATURE_MAX: 17.0}, "must be 4 numbers"),
    ({P.NUM_EXAMPLES: 0}, "num-examples 0 outside the bound [1, 1e+07]"),
    ({P.NUM_EXAMPLES: 41}, "num-examples 41 exceeds the 40 scenes of its manifest partition"),
    ({P.NUM_EXAMPLES: 2.5}, "not a whole number"),
    ({P.NUM_EXAMPLES: [40]}, "num-examples must be a number"),
    ({P.CLIENT_ID: 7}, "client id 7 is not a partition of the manifest"),
    ({P.CLIENT_ID: -1}, "client-id -1 outside"),
])
def test_a_bad_describe_is_refused_with_its_reason(changes: dict, words: str) -> None:
    with pytest.raises(R.ReportError, match=None) as exc:
        R.describe_reply(_describe(**changes), {P.CITY: "PIT"}, {3: 40})
    assert words in str(exc.value)


def test_describe_needs_every_key_and_a_short_city() -> None:
    for key in (P.CLIENT_ID, P.NUM_EXAMPLES, P.FEATURE_MIN, P.FEATURE_MAX):
        with pytest.raises(R.ReportError, match=f"metrics lack '{key}'"):
            R.describe_reply({k: v for k, v in _describe().items() if k != key}, None)
    with pytest.raises(R.ReportError, match="city"):
        R.describe_reply(_describe(), {P.CITY: "x" * 65})
    assert R.describe_reply(_describe(), None).city == ""
    assert R.describe_reply(_describe(**{P.NUM_EXAMPLES: 10**6}), None).num_examples == 10**6  # no manifest


def test_kappa_interval_bounds_the_mean_of_any_scenes_in_the_box() -> None:
    norm = NormConstants(np.array([0.0, 0.5, 0.0, 3.0]), np.array([4.0, 20.0, 100.0, 120.0]))
    lo, hi = R.kappa_interval(norm, GOOD_MIN, GOOD_MAX)
    assert 0.0 <= lo < hi <= norm.s
    rng = np.random.default_rng(0)
    scenes = rng.uniform(GOOD_MIN, GOOD_MAX, size=(500, 4))
    kappa = complexity(scenes, norm)
    assert lo <= kappa.min() and kappa.max() <= hi
    assert R.kappa_mean(float(kappa.mean()), norm, GOOD_MIN, GOOD_MAX) == float(kappa.mean())
    for bad, words in ((1e9, "kappa-mean 1e+09 outside"), (-0.5, "outside"), (hi + 0.01, "outside"),
                       (math.nan, "non-finite kappa-mean"), ("3", "must be a number")):
        with pytest.raises(R.ReportError, match=None) as exc:
            R.kappa_mean(bad, norm, GOOD_MIN, GOOD_MAX)
        assert words in str(exc.value)


def test_the_whole_box_of_the_constants_gives_zero_to_s() -> None:
    norm = NormConstants(np.array(GOOD_MIN), np.array(GOOD_MAX))
    assert R.kappa_interval(norm, GOOD_MIN, GOOD_MAX) == pytest.approx((0.0, float(norm.s)))


@pytest.mark.parametrize(("key", "good", "bad", "words"), [
    ("loss", 3.2, 1e7, "loss 1e+07 outside the bound [-1000, 1e+06]"),
    ("loss", -13.0, -1e4, "outside the bound"),
    ("nll", 5.0, math.inf, "non-finite nll inf"),
    ("nll", -20.0, 2e6, "nll 2e+06 outside"),
    ("au", 0.8, -0.1, "au -0.1 outside the bound [0, 10000]"),
    ("au", 0.8, 1e5, "outside"),
    ("loss-sq", 10.0, -1.0, "outside"),
    ("my-value", 1e300, math.nan, "non-finite my-value nan"),
])
def test_selection_values_are_bounded(key: str, good: float, bad: float, words: str) -> None:
    assert R.values_reply({P.CLIENT_ID: 1, P.NUM_EXAMPLES: 9, key: good}, [key], 9) == {key: good}
    with pytest.raises(R.ReportError) as exc:
        R.values_reply({P.CLIENT_ID: 1, P.NUM_EXAMPLES: 9, key: bad}, [key], 9)
    assert words in str(exc.value)


def test_values_and_train_counts_must_be_the_registered_ones() -> None:
    with pytest.raises(R.ReportError, match="num-examples 9000 differs from the 9 the client registered with"):
        R.values_reply({P.NUM_EXAMPLES: 9000, "loss": 1.0}, ["loss"], 9)
    with pytest.raises(R.ReportError, match="metrics lack 'nll'"):
        R.values_reply({P.NUM_EXAMPLES: 9}, ["nll"], 9)
    assert R.train_metrics({P.LOSS: 1.5, P.NUM_EXAMPLES: 9, P.DURATION: 2.0}, 9) == (1.5, 9, 2.0)
    for metrics, words in (({P.LOSS: 1.5, P.NUM_EXAMPLES: 10, P.DURATION: 2.0}, "differs"),
                           ({P.LOSS: math.nan, P.NUM_EXAMPLES: 9, P.DURATION: 2.0}, "non-finite training loss nan"),
                           ({P.LOSS: 1e12, P.NUM_EXAMPLES: 9, P.DURATION: 2.0}, "training loss 1e+12 outside"),
                           ({P.LOSS: 1.5, P.NUM_EXAMPLES: 9, P.DURATION: -1.0}, "duration-s -1 outside"),
                           ({P.LOSS: 1.5, P.NUM_EXAMPLES: 9}, "metrics lack 'duration-s'")):
        with pytest.raises(R.ReportError) as exc:
            R.train_metrics(metrics, 9)
        assert words in str(exc.value)


def test_client_ids_and_key_fingerprints() -> None:
    assert R.reply_client_id({P.CLIENT_ID: 4}) == 4
    for metrics, words in ((None, "reply lacks 'metrics'"), ({}, "metrics lack 'client-id'"),
                           ({P.CLIENT_ID: [4]}, "must be a number"), ({P.CLIENT_ID: True}, "must be a number"),
                           ({P.CLIENT_ID: 4.5}, "not a whole number")):
        with pytest.raises(R.ReportError) as exc:
            R.reply_client_id(metrics)
        assert words in str(exc.value)
    assert R.key_fingerprint(b"") == "" and len(R.key_fingerprint(b"key")) == 64
    assert R.partition_sizes({0: ["a", "b"], 1: ["c"]}) == {0: 2, 1: 1}


def test_real_and_synthetic_feature_ranges_are_well_inside_the_bounds() -> None:
    """The ranges measured on the 46 real v1.1 sample scenes and the synthetic presets (docs/threat-model.md)."""
    for fmin, fmax in (([0, 2.39, 100.0, 5], [2, 17.01, 100.0, 101]), ([0, 0.40, 0.08, 3], [2, 19.24, 100.0, 69])):
        R.feature_range([float(x) for x in fmin], [float(x) for x in fmax])


def test_only_flowers_simulation_grid_counts_as_simulated() -> None:
    from flwr.superlink.grid.inmemory_grid import InMemoryGrid

    assert R.simulated(InMemoryGrid.__new__(InMemoryGrid)) and not R.simulated(object())
