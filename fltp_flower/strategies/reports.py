"""Checks of what clients report before the server uses it (docs/threat-model.md documents every bound).

Every value a selector or FedAvg uses is self-reported by a client: the raw complexity-feature min/max and K_c
(describe), κ̄_c (complexity), loss / NLL / AU (values query), loss and K_c (train), and the client id itself.
Each check here raises `ReportError` with a one-line reason; the strategy then leaves that client out of the
step and records the reason on `/fl/round/failures`. No Flower imports: plain mappings of metric values.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fltp_flower import protocol as P
from fltp_flower.data.complexity import FEATURE_NAMES, MAX_INTERSECTION_DIST_M, NormConstants, complexity
from fltp_flower.strategies.selectors import AU, LOSS, LOSS_SQ, NLL, NUM_EXAMPLES

# ---------------------------------------------------------------- physical bounds of the raw features (SPEC §5)
MAX_LEFT_TURNS = 4  # t: turn starts are > 10 of the 40 window indices apart, so at most 4 fit (0, 11, 22, 33)
MAX_SPEED_MPS = 70.0  # v: 252 km/h mean over 4.9 s; real Argoverse / synthetic scenes stay below 20 m/s
MAX_DISTANCE_M = MAX_INTERSECTION_DIST_M  # d: clipped to 100 m by its definition
MAX_TRACKS = 1000  # λ: unique track ids of one 5 s scene; the real v1.1 samples have at most 101
FEATURE_BOUNDS: dict[str, tuple[float, float]] = {
    "t": (0.0, float(MAX_LEFT_TURNS)),
    "v": (0.0, MAX_SPEED_MPS),
    "d": (0.0, MAX_DISTANCE_M),
    "lambda": (1.0, float(MAX_TRACKS)),  # the focal agent is always one track
}
COUNT_FEATURES = ("t", "lambda")  # counts: their min/max must be whole numbers

# ---------------------------------------------------------------- the other reported values
MAX_NUM_EXAMPLES = 10_000_000  # K_c: ~50 times the whole Argoverse v1.1 training split (205,942 scenes)
KAPPA_TOLERANCE = 1e-6  # slack on κ̄_c's interval for floating-point rounding of the client's mean
LOSS_BOUNDS = (-1e3, 1e6)  # mean training loss; honest ones are > -30 (log 2b with b >= 1e-6) and O(1-100)
NLL_BOUNDS = (-1e3, 1e6)  # mean target NLL (SPEC §2), same reasoning
AU_BOUNDS = (0.0, 1e4)  # mean Laplace scale b in metres (b > 0); 10 km is far beyond any forecast
LOSS_SQ_BOUNDS = (0.0, LOSS_BOUNDS[1] ** 2)  # mean squared per-scene loss (Oort)
MAX_DURATION_S = 7 * 24 * 3600.0  # reported local-training time (recorded only)
MAX_CITY_CHARS = 64
VALUE_BOUNDS: dict[str, tuple[float, float]] = {LOSS: LOSS_BOUNDS, NLL: NLL_BOUNDS, AU: AU_BOUNDS,
                                                LOSS_SQ: LOSS_SQ_BOUNDS}
MAX_CLIENT_ID = 2**63 - 1


class ReportError(ValueError):
    """A reported value the server refuses; `str(exc)` is the reason recorded in the round log."""


@dataclass(frozen=True)
class Description:
    """A checked describe reply."""

    client_id: int
    num_examples: int
    feature_min: list[float]
    feature_max: list[float]
    city: str


def _scalar(name: str, value: Any) -> float:
    """`value` as a float when it is one real number (int or float, not bool, not a list)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ReportError(f"{name} must be a number, got {type(value).__name__} {value!r:.60}")
    return float(value)


def metric(metrics: Mapping[str, Any], key: str) -> Any:
    """metrics[key]; ReportError when the reply lacks it."""
    if key not in metrics:
        raise ReportError(f"metrics lack {key!r}")
    return metrics[key]


def bounded(name: str, value: Any, low: float, high: float) -> float:
    """A finite number within [low, high]."""
    x = _scalar(name, value)
    if not math.isfinite(x):
        raise ReportError(f"non-finite {name} {x}")
    if not low <= x <= high:
        raise ReportError(f"{name} {x:.6g} outside the bound [{low:g}, {high:g}]")
    return x


def _whole(name: str, value: Any, low: int, high: int) -> int:
    x = bounded(name, value, low, high)
    if not x.is_integer():
        raise ReportError(f"{name} {x!r} is not a whole number")
    return int(x)


def client_id(value: Any) -> int:
    """A client id: a whole number in [0, 2^63)."""
    return _whole(P.CLIENT_ID, value, 0, MAX_CLIENT_ID)


def reply_client_id(metrics: Mapping[str, Any] | None) -> int:
    """The client id a reply's "metrics" record names."""
    if metrics is None:
        raise ReportError("reply lacks 'metrics'")
    return client_id(metric(metrics, P.CLIENT_ID))


def num_examples(value: Any, expected: int | None = None, partition_size: int | None = None) -> int:
    """K_c: a whole number in [1, MAX_NUM_EXAMPLES], equal to `expected` (the value the client registered
    with) and at most `partition_size` (its manifest partition's scenes; a bad scene file may be left out)."""
    k = _whole(P.NUM_EXAMPLES, value, 1, MAX_NUM_EXAMPLES)
    if expected is not None and k != expected:
        raise ReportError(f"num-examples {k} differs from the {expected} the client registered with")
    if partition_size is not None and k > partition_size:
        raise ReportError(f"num-examples {k} exceeds the {partition_size} scenes of its manifest partition")
    return k


def feature_range(fmin: Any, fmax: Any) -> tuple[list[float], list[float]]:
    """Raw-feature min/max [t, v, d, λ]: 4 finite numbers each, min <= max, both within `FEATURE_BOUNDS`,
    whole numbers for the counts t and λ."""
    out: list[list[float]] = []
    for key, values in ((P.FEATURE_MIN, fmin), (P.FEATURE_MAX, fmax)):
        if not isinstance(values, (list, tuple)) or len(values) != len(FEATURE_NAMES):
            raise ReportError(f"{key} must be {len(FEATURE_NAMES)} numbers {FEATURE_NAMES}, got {values!r:.80}")
        row = []
        for name, x in zip(FEATURE_NAMES, values, strict=True):
            low, high = FEATURE_BOUNDS[name]
            label = f"{key} of {name}"
            row.append(float(_whole(label, x, int(low), int(high))) if name in COUNT_FEATURES
                       else bounded(label, x, low, high))
        out.append(row)
    for name, low, high in zip(FEATURE_NAMES, *out, strict=True):
        if low > high:
            raise ReportError(f"feature {name}: min {low:.6g} > max {high:.6g}")
    return out[0], out[1]


def city(value: Any) -> str:
    if not isinstance(value, str) or len(value) > MAX_CITY_CHARS:
        raise ReportError(f"city must be a string of at most {MAX_CITY_CHARS} characters, got {value!r:.80}")
    return value


def describe_reply(metrics: Mapping[str, Any], config: Mapping[str, Any] | None,
                   partition_sizes: Mapping[int, int] | None = None,
                   public: NormConstants | None = None) -> Description:
    """Check a describe reply; with `partition_sizes` (the manifest is the federation's) the id must be one of
    its partitions and K_c at most that partition's size. With `public` (norm = "public") the reply's feature
    min/max are neither needed nor kept: the description holds the public bounds."""
    cid = client_id(metric(metrics, P.CLIENT_ID))
    size = None
    if partition_sizes is not None:
        if cid not in partition_sizes:
            raise ReportError(f"client id {cid} is not a partition of the manifest "
                              f"({len(partition_sizes)} clients)")
        size = int(partition_sizes[cid])
    k = num_examples(metric(metrics, P.NUM_EXAMPLES), partition_size=size)
    if public is None:
        fmin, fmax = feature_range(metric(metrics, P.FEATURE_MIN), metric(metrics, P.FEATURE_MAX))
    else:
        fmin, fmax = public.fmin.tolist(), public.fmax.tolist()
    place = city(config.get(P.CITY, "")) if config is not None else ""
    return Description(cid, k, fmin, fmax, place)


def kappa_interval(norm: NormConstants, fmin: Sequence[float], fmax: Sequence[float]) -> tuple[float, float]:
    """[lo, hi] that a client's κ̄_c must lie in, given its reported raw min/max and the global constants:
    κ rises with t, v, λ and falls with d, so its extremes are at the corners of the client's own box. For a
    client whose range lies inside the constants (every client of the first registration) this is within
    [0, s]; a later client beyond them may leave [0, s] as the unclipped κ of SPEC §5 does."""
    lo_f, hi_f = np.asarray(fmin, np.float64), np.asarray(fmax, np.float64)
    easiest = np.where(np.arange(len(FEATURE_NAMES)) == FEATURE_NAMES.index("d"), hi_f, lo_f)
    hardest = np.where(np.arange(len(FEATURE_NAMES)) == FEATURE_NAMES.index("d"), lo_f, hi_f)
    lo, hi = complexity(np.stack([easiest, hardest]), norm)
    return float(lo), float(hi)


def kappa_mean(value: Any, norm: NormConstants, fmin: Sequence[float], fmax: Sequence[float],
               noise_tail: float = 0.0) -> float:
    """κ̄_c: finite and within `kappa_interval` (itself within [0, s] unless the client's range leaves the
    constants), widened by `noise_tail` either side for a noisy report (report-epsilon)."""
    lo, hi = kappa_interval(norm, fmin, fmax)
    slack = KAPPA_TOLERANCE * max(1.0, float(norm.s)) + noise_tail
    x = _scalar(P.KAPPA_MEAN, value)
    if not math.isfinite(x):
        raise ReportError(f"non-finite {P.KAPPA_MEAN} {x}")
    if not lo - slack <= x <= hi + slack:
        raise ReportError(f"{P.KAPPA_MEAN} {x:.6g} outside [{lo:.6g}, {hi:.6g}] (s = {norm.s}), the range its "
                          f"reported feature min/max allow")
    return x


def selection_value(key: str, value: Any, expected_examples: int | None = None,
                    bounds: Mapping[str, tuple[float, float]] | None = None) -> float:
    """One queried value: `bounds[key]` when given (a noisy report's interval), else `VALUE_BOUNDS[key]` for the
    known keys, K_c for num-examples, finite otherwise."""
    if key == NUM_EXAMPLES:
        return float(num_examples(value, expected_examples))
    low, high = (bounds or {}).get(key) or VALUE_BOUNDS.get(key, (-math.inf, math.inf))
    return bounded(key, value, low, high)


def values_reply(metrics: Mapping[str, Any], keys: Sequence[str], expected_examples: int | None,
                 bounds: Mapping[str, tuple[float, float]] | None = None) -> dict[str, float]:
    """The asked `keys` of a values reply, each checked (`bounds` replace `VALUE_BOUNDS` per key); a num-examples
    the reply carries must be K_c."""
    if P.NUM_EXAMPLES in metrics:
        num_examples(metrics[P.NUM_EXAMPLES], expected_examples)
    return {key: selection_value(key, metric(metrics, key), expected_examples, bounds) for key in keys}


def train_metrics(metrics: Mapping[str, Any], expected_examples: int | None) -> tuple[float, int, float]:
    """(loss, K_c, duration) of a train reply: loss within `LOSS_BOUNDS`, K_c the registered one, duration
    within [0, MAX_DURATION_S]."""
    for key in (P.LOSS, P.NUM_EXAMPLES, P.DURATION):
        metric(metrics, key)
    loss = bounded("training loss", metrics[P.LOSS], *LOSS_BOUNDS)
    k = num_examples(metrics[P.NUM_EXAMPLES], expected_examples)
    duration = bounded(P.DURATION, metrics[P.DURATION], 0.0, MAX_DURATION_S)
    return loss, k, duration


def key_fingerprint(public_key: bytes) -> str:
    """sha256 hex of a SuperNode's public key as the SuperLink holds it ("" for none)."""
    return hashlib.sha256(public_key).hexdigest() if public_key else ""


def simulated(grid: object) -> bool:
    """Whether `grid` is Flower's simulation grid (every node is then a partition of the run's manifest)."""
    return type(grid).__name__ == "InMemoryGrid"


def partition_sizes(clients: Mapping[int, Sequence[str]]) -> dict[int, int]:
    """Client id -> number of scenes of its manifest partition (`Manifest.clients`)."""
    return {int(c): len(ids) for c, ids in clients.items()}
