"""The registered analysis (docs/preregistration.md): paired t over seeds with Holm's correction within a
family of comparisons, two one-sided tests (TOST) for "no practical difference", the verdict each gives, and the
power calculation that sets the number of seeds. Differences are contender − reference per seed, in metres;
lower is better, so the paper's direction is a negative difference."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats


def paired_interval(diff: np.ndarray, level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high) of paired differences with a t interval; low = high = nan for fewer than 2 pairs."""
    n = diff.shape[0]
    mean = float(diff.mean()) if n else float("nan")
    if n < 2:
        return mean, float("nan"), float("nan")
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * diff.std(ddof=1) / math.sqrt(n))
    return mean, mean - half, mean + half


def paired_t(diff: Sequence[float]) -> tuple[float, float]:
    """(t, two-sided p) of the paired differences (n,) against 0; nan for fewer than 2 or zero spread."""
    d = np.asarray(diff, dtype=float)
    if d.size < 2 or d.std(ddof=1) == 0:
        return float("nan"), float("nan")
    t = float(d.mean() / (d.std(ddof=1) / math.sqrt(d.size)))
    return t, float(2 * stats.t.sf(abs(t), d.size - 1))


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values (same order as given; nan stays nan and is not counted)."""
    p = np.asarray(pvalues, dtype=float)
    known = np.flatnonzero(~np.isnan(p))
    out = np.full(p.shape, np.nan)
    order = known[np.argsort(p[known], kind="stable")]
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(order) - rank) * p[i]))
        out[i] = running
    return [float(x) for x in out]


def tost(diff: Sequence[float], margin: float) -> float:
    """p of the two one-sided tests that the mean difference lies within (−margin, margin): the larger of the
    two one-sided p-values (equivalence at level a when p < a, i.e. the 1 − 2a interval inside the margin)."""
    d = np.asarray(diff, dtype=float)
    if d.size < 2 or d.std(ddof=1) == 0:
        return float("nan")
    se = d.std(ddof=1) / math.sqrt(d.size)
    lower = stats.t.sf((d.mean() + margin) / se, d.size - 1)  # H0: mean <= -margin
    upper = stats.t.cdf((d.mean() - margin) / se, d.size - 1)  # H0: mean >= +margin
    return float(max(lower, upper))


@dataclass(frozen=True)
class Verdict:
    label: str  # "holds" | "reversed" | "equivalent within the margin" | "inconclusive (...)"
    mean: float
    low: float  # the 95 % paired t interval
    high: float
    p_holm: float
    p_tost: float


def verdict(diff: Sequence[float], p_holm: float, margin: float, level: float = 0.05) -> Verdict:
    """The registered verdict for one comparison: *holds* (Holm-adjusted p < level, difference negative),
    *reversed* (p < level, positive), *equivalent within the margin* (TOST p < level), else *inconclusive*,
    naming the interval's width and the margin."""
    d = np.asarray(diff, dtype=float)
    mean, low, high = paired_interval(d, 1 - level)
    half = (high - low) / 2
    p_tost = tost(d, margin)
    if p_holm < level:
        label = "holds" if mean < 0 else "reversed"
    elif p_tost < level:
        label = "equivalent within the margin"
    else:
        label = f"inconclusive (the interval is {2 * half:.2f} m wide, the margin ±{margin:.2f} m)"
    return Verdict(label, mean, low, high, p_holm, p_tost)


def power(n: int, effect: float, sd: float, level: float) -> float:
    """Power of the two-sided paired t test at `level` with n seeds when the true mean difference is `effect`
    and the differences' standard deviation `sd` (noncentral t)."""
    if n < 2:
        return 0.0
    df, nc = n - 1, abs(effect) / (sd / math.sqrt(n))
    crit = stats.t.ppf(1 - level / 2, df)
    return float(stats.nct.sf(crit, df, nc) + stats.nct.cdf(-crit, df, nc))


def seeds_for_power(effect: float, sd: float, level: float, target: float = 0.8, most: int = 200) -> int:
    """The fewest seeds (>= 2) with `power` >= target; ValueError when even `most` do not reach it."""
    for n in range(2, most + 1):
        if power(n, effect, sd, level) >= target:
            return n
    raise ValueError(f"{most} seeds do not reach power {target} for effect {effect} m at sd {sd} m")


MARGIN_M = 0.10  # docs/preregistration.md §3: |mean minFDE difference| below this is "no practical difference"
EFFECT_M = 0.15  # §4: the true difference the seeds are powered for
SD_FLOOR_M = 0.16  # §4: the largest paired sd seen at size small (FLTP-DR − High Loss, α = 0.1)
OUTCOME = "minFDE"  # §2: at the final round


def registered_rows(diffs: dict[str, Sequence[float]], margin: float = MARGIN_M) -> list[dict[str, object]]:
    """The registered family ({"contender − reference": per-seed differences}) -> one row per comparison: seeds,
    mean [95 % interval], Holm-adjusted p, TOST p, verdict."""
    names = list(diffs)
    adjusted = holm([paired_t(diffs[n])[1] for n in names])
    rows = []
    for name, p in zip(names, adjusted, strict=True):
        v = verdict(diffs[name], p, margin)
        rows.append({"comparison": name, "seeds": len(diffs[name]),
                     f"Δ{OUTCOME} [95 %]": f"{v.mean:+.3f} [{v.low:+.3f}, {v.high:+.3f}]",
                     "p (Holm)": f"{v.p_holm:.3g}", "p (TOST)": f"{v.p_tost:.3g}", "verdict": v.label})
    return rows


def seeds_needed(diffs: dict[str, Sequence[float]], effect: float = EFFECT_M, floor: float = SD_FLOOR_M,
                 family: int = 3) -> tuple[float, int]:
    """§4's rule: sigma = max(the paired differences' sd pooled over the comparisons, `floor`), and the fewest
    seeds with power 0.8 for `effect` at level 0.05 / `family`. Returns (sigma, n)."""
    squares, dof = 0.0, 0
    for d in diffs.values():
        x = np.asarray(d, dtype=float)
        if x.size >= 2:
            squares += float(((x - x.mean()) ** 2).sum())
            dof += x.size - 1
    pooled = math.sqrt(squares / dof) if dof else 0.0
    sigma = max(pooled, floor)
    return sigma, seeds_for_power(effect, sigma, 0.05 / family)
