"""The registered analysis: paired t, Holm, TOST, verdicts, power (fltp_flower/experiments/registered.py),
checked against independent computations (scipy's own tests, simulation)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from fltp_flower.experiments.registered import holm, paired_t, power, seeds_for_power, tost, verdict


def test_paired_t_is_scipys_one_sample_test() -> None:
    d = np.array([-0.2, -0.05, -0.31, 0.04, -0.12])
    t, p = paired_t(d)
    ref = stats.ttest_1samp(d, 0.0)
    assert t == pytest.approx(ref.statistic) and p == pytest.approx(ref.pvalue)
    assert np.isnan(paired_t([0.1])[1]) and np.isnan(paired_t([0.1, 0.1])[1])


def test_holm_steps_down_and_keeps_order() -> None:
    adjusted = holm([0.01, 0.04, 0.03, float("nan")])
    # sorted 0.01, 0.03, 0.04 -> 3 x 0.01, 2 x 0.03, max(0.06, 1 x 0.04)
    assert adjusted[:3] == pytest.approx([0.03, 0.06, 0.06]) and np.isnan(adjusted[3])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])


def test_tost_is_the_larger_one_sided_p_and_matches_the_90_percent_interval() -> None:
    rng = np.random.default_rng(0)
    d = rng.normal(0.01, 0.05, size=12)
    se = d.std(ddof=1) / np.sqrt(12)
    half90 = stats.t.ppf(0.95, 11) * se
    for margin in (0.02, 0.05, 0.2):
        inside = abs(d.mean()) + half90 < margin
        assert (tost(d, margin) < 0.05) == inside
    assert tost(d, 1.0) < 1e-6 and tost(d, 0.0) >= 0.5


def test_verdicts_follow_the_registered_rules() -> None:
    better = np.array([-0.30, -0.25, -0.35, -0.28, -0.32, -0.27])
    assert verdict(better, paired_t(better)[1], margin=0.1).label == "holds"
    assert verdict(-better, paired_t(-better)[1], margin=0.1).label == "reversed"
    same = np.array([0.01, -0.01, 0.02, -0.02, 0.0, 0.01, -0.01, 0.0])
    assert verdict(same, paired_t(same)[1], margin=0.1).label == "equivalent within the margin"
    noisy = np.array([0.5, -0.6, 0.3, -0.2])
    v = verdict(noisy, paired_t(noisy)[1], margin=0.1)
    assert v.label.startswith("inconclusive (the interval is") and "margin ±0.10 m" in v.label
    assert v.high - v.low == pytest.approx(float(v.label.split("is ")[1].split(" m")[0]), abs=0.01)
    # the Holm-adjusted p decides, not the raw one
    assert verdict(better, 0.2, margin=0.01).label.startswith("inconclusive")


def test_power_matches_simulation_and_the_seed_count_is_the_smallest_reaching_it() -> None:
    rng = np.random.default_rng(1)
    n, effect, sd, level = 8, 0.1, 0.1, 0.05
    rejections = [stats.ttest_1samp(rng.normal(effect, sd, n), 0.0).pvalue < level for _ in range(4000)]
    assert power(n, effect, sd, level) == pytest.approx(np.mean(rejections), abs=0.03)
    k = seeds_for_power(0.1, 0.1, 0.05 / 3)
    assert power(k, 0.1, 0.1, 0.05 / 3) >= 0.8 > power(k - 1, 0.1, 0.1, 0.05 / 3)
    with pytest.raises(ValueError, match="do not reach power"):
        seeds_for_power(0.001, 1.0, 0.05, most=10)


def test_the_registered_rows_adjust_within_the_family_and_the_seed_rule_floors_sigma() -> None:
    from fltp_flower.experiments.registered import registered_rows, seeds_needed

    better = [-0.30, -0.25, -0.35, -0.28, -0.32, -0.27]
    rows = registered_rows({"a − b": better, "a − c": [0.5, -0.6, 0.3, -0.2]})
    assert [r["comparison"] for r in rows] == ["a − b", "a − c"] and rows[0]["seeds"] == 6
    assert rows[0]["verdict"] == "holds" and rows[1]["verdict"].startswith("inconclusive")
    raw = paired_t(better)[1]
    assert float(rows[0]["p (Holm)"]) == pytest.approx(2 * raw, rel=1e-2)  # the smaller of two p, times 2
    sigma, n = seeds_needed({"x": [0.0, 0.01], "y": [0.0, 0.01]}, effect=0.15, floor=0.16, family=3)
    assert sigma == 0.16 and n == seeds_for_power(0.15, 0.16, 0.05 / 3)
    sigma, n = seeds_needed({"x": [0.0, 0.3], "y": [0.1, 0.4, 0.1]}, floor=0.16)  # pooled over 3 dof
    pooled = np.sqrt((0.3**2 / 2 + 2 * np.var([0.1, 0.4, 0.1], ddof=1)) / 3)
    assert sigma == pytest.approx(pooled) and n == seeds_for_power(0.15, pooled, 0.05 / 3)
