"""What selection itself reveals (docs/threat-model.md §6): public normalisation bounds instead of the clients'
raw feature min/max (`norm = "public"`), and the Laplace mechanism on the loss and κ̄_c reports
(`report-epsilon`). No Flower imports: the ClientApp draws the noise, the strategy checks and accounts for it.

Mechanism: a report f(D_c) is clipped to a fixed interval [lo, hi] and released as clip(f(D_c)) + Laplace(b),
b = (hi − lo)/ε. Neighbouring datasets: client c's whole dataset D_c replaced by any other D_c' (any scenes, any
number of them), everything else (the other clients, the global model and the constants it is sent) fixed.
Any two clipped values differ by at most hi − lo, the sensitivity, so one report is ε-DP for that relation and
a client's k reports compose to k·ε (basic composition).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fltp_flower.data.complexity import FEATURE_NAMES, MAX_INTERSECTION_DIST_M, SCALE, NormConstants

NORMS = ("federated", "public")
# Public bounds of the raw features [t, v, d, λ] (norm = "public"; the reasons are in docs/threat-model.md §6).
# A scene beyond a bound is scored as if it were at the bound (clipped client-side), so κ ∈ [0, s].
PUBLIC_BOUNDS: dict[str, tuple[float, float]] = {
    "t": (0.0, 4.0),  # exact: turn starts > 10 of the 40 window indices apart, at most 4 (0, 11, 22, 33)
    "v": (0.0, 30.0),  # 108 km/h: above both real cities' urban limits and the generator's 17.5 m/s x 1.15
    "d": (0.0, MAX_INTERSECTION_DIST_M),  # exact: d is capped at 100 m by its definition
    "lambda": (1.0, 150.0),  # the focal agent is one track; real v1.1 samples reach 101, the synthetic city 69
}
PUBLIC_NORM = NormConstants(np.array([PUBLIC_BOUNDS[f][0] for f in FEATURE_NAMES]),
                            np.array([PUBLIC_BOUNDS[f][1] for f in FEATURE_NAMES]))
KAPPA_RANGE = (0.0, float(SCALE))  # κ̄_c is clipped to [0, s] before noise
NOISE_TAIL = 40.0  # the server accepts a noisy report up to 40 scales beyond its range: P(|Laplace| > 40 b) = e^-40
KAPPA_STREAM, LOSS_STREAM = 0x4B41, 0x4C53  # separate noise streams for the two kinds of report
NOISE_SEED_KEY = "noise-seed"  # node-config key: the client's own secret noise seed (deployment)


def norm_mode(value: str) -> str:
    """The run-config `norm`, checked."""
    if value not in NORMS:
        raise ValueError(f"run-config norm must be one of {NORMS}, got {value!r}")
    return value


def public_features(features: np.ndarray) -> np.ndarray:
    """(S, 4) raw features clipped to `PUBLIC_BOUNDS` (what a client scores under norm = "public")."""
    return np.clip(np.asarray(features, np.float64), PUBLIC_NORM.fmin, PUBLIC_NORM.fmax)


def parse_epsilon(value: Any) -> float:
    """The run-config `report-epsilon` as a float: 0 for "" or 0 (no noise); ValueError naming the key when it
    is not a finite number >= 0."""
    text = str(value).strip()
    if text == "":
        return 0.0
    try:
        eps = float(text)
    except ValueError:
        eps = math.nan
    if not math.isfinite(eps) or eps < 0:
        raise ValueError(f"run-config report-epsilon must be a number >= 0 (0 or \"\" = no noise), got {value!r}")
    return eps


@dataclass(frozen=True)
class ReportNoise:
    """ε of each report and the clipping ranges: loss in [0, loss_clip], κ̄_c in `KAPPA_RANGE`."""

    epsilon: float
    loss_clip: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.epsilon) and self.epsilon > 0):
            raise ValueError(f"report-epsilon must be > 0 for noise, got {self.epsilon!r}")
        if not (math.isfinite(self.loss_clip) and self.loss_clip > 0):
            raise ValueError(f"run-config loss-clip must be a finite number > 0, got {self.loss_clip!r}")

    @property
    def loss_range(self) -> tuple[float, float]:
        return 0.0, float(self.loss_clip)

    def scale(self, low: float, high: float) -> float:
        """Laplace scale b = sensitivity / ε, the sensitivity being the clipped range high − low."""
        return (high - low) / self.epsilon

    def tail(self, low: float, high: float) -> float:
        """How far beyond [low, high] the server accepts a noisy report of it: `NOISE_TAIL` scales."""
        return NOISE_TAIL * self.scale(low, high)

    def accepted(self, low: float, high: float) -> tuple[float, float]:
        """The interval the server accepts a noisy report of [low, high] in."""
        return low - self.tail(low, high), high + self.tail(low, high)

    def to_dict(self) -> dict[str, Any]:
        return {"epsilon": self.epsilon, "loss_clip": self.loss_clip, "loss_range": list(self.loss_range),
                "kappa_range": list(KAPPA_RANGE)}


def report_noise(epsilon: Any, loss_clip: float) -> ReportNoise | None:
    """The run config's noise settings (`report-epsilon`, `loss-clip`); None when noise is off."""
    eps = parse_epsilon(epsilon)
    return ReportNoise(eps, float(loss_clip)) if eps > 0 else None


def noise_seed(node_config: Mapping[str, Any], run_seed: int) -> int:
    """The seed a client draws its noise from: the node config's secret `noise-seed` when set, else the run
    seed (reproducible, but then anyone who knows the run config can subtract the noise)."""
    if NOISE_SEED_KEY not in node_config:
        return int(run_seed)
    value = node_config[NOISE_SEED_KEY]
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"node-config {NOISE_SEED_KEY} must be a whole number >= 0, got {value!r}")
    return value


def noise_generator(seed: int, stream: int, client_id: int, server_round: int = 0,
                    query: bytes = b"") -> np.random.Generator:
    """The generator of one report's noise: a pure function of (seed, report kind, client id, round, query).
    `query` (the bytes of what was asked: the weights, the constants) makes a different question in the same
    round get independent noise, so two answers cannot be subtracted to cancel it; the same question gets the
    same answer, which reveals nothing more."""
    digest = int.from_bytes(hashlib.sha256(query).digest()[:16], "little")
    return np.random.default_rng(np.random.SeedSequence([int(seed), stream, int(client_id), int(server_round),
                                                         digest]))


def laplace_report(value: float, low: float, high: float, epsilon: float, rng: np.random.Generator) -> float:
    """clip(value, low, high) + Laplace(0, (high − low)/ε): ε-DP w.r.t. any change of the data behind `value`."""
    if not high > low or not epsilon > 0:
        raise ValueError(f"laplace_report needs low < high and epsilon > 0, got [{low}, {high}], {epsilon}")
    return float(np.clip(value, low, high) + rng.laplace(0.0, (high - low) / epsilon))


def noisy_loss(loss: float, noise: ReportNoise, seed: int, client_id: int, server_round: int,
               query: bytes = b"") -> float:
    """A client's loss report of round `server_round` under `noise` (`query`: the weights it was asked under)."""
    rng = noise_generator(seed, LOSS_STREAM, client_id, server_round, query)
    return laplace_report(loss, *noise.loss_range, noise.epsilon, rng)


def noisy_kappa(kappa: float, noise: ReportNoise, seed: int, client_id: int, query: bytes = b"") -> float:
    """A client's κ̄_c report (`query`: the constants it was computed under). The noise does not depend on the
    round: asked again under the same constants (a re-registration) a client repeats the same value."""
    rng = noise_generator(seed, KAPPA_STREAM, client_id, 0, query)
    return laplace_report(kappa, *KAPPA_RANGE, noise.epsilon, rng)


def query_bytes(arrays: Iterable[tuple[str, bytes]]) -> bytes:
    """The bytes that identify a question: its (name, data) pairs in name order."""
    return b"".join(name.encode() + b"\0" + data for name, data in sorted(arrays))


@dataclass
class PrivacyLedger:
    """Per client, the reports it released and the ε they spent (basic composition). A report counts as
    released when the client was asked for it, whether or not its reply was used."""

    noise: ReportNoise
    kappa_reports: dict[int, int] = field(default_factory=dict)
    loss_reports: dict[int, int] = field(default_factory=dict)

    def charge(self, kind: str, clients: Iterable[int]) -> None:
        book = self.kappa_reports if kind == "kappa" else self.loss_reports
        for c in clients:
            book[int(c)] = book.get(int(c), 0) + 1

    def spent(self, client_id: int) -> float:
        # κ̄_c is charged once however often it is asked: a repeated question gets the same noisy answer
        kappa = min(self.kappa_reports.get(client_id, 0), 1)
        return self.noise.epsilon * (kappa + self.loss_reports.get(client_id, 0))

    def record(self, server_round: int, norm: str, loss_now: Iterable[int] = ()) -> dict[str, Any]:
        """The `/fl/round/report-privacy` message (docs/mcap-schema.md)."""
        ids = sorted(set(self.kappa_reports) | set(self.loss_reports))
        clients = [{"id": c, "kappa_reports": min(self.kappa_reports.get(c, 0), 1),
                    "loss_reports": self.loss_reports.get(c, 0), "epsilon": self.spent(c)} for c in ids]
        return {"round": server_round, "norm": norm, **self.noise.to_dict(),
                "loss_reports_now": sorted(int(c) for c in loss_now), "clients": clients,
                "epsilon_total": max((x["epsilon"] for x in clients), default=0.0)}

    def state_dict(self) -> dict[str, Any]:
        return {"kappa": dict(self.kappa_reports), "loss": dict(self.loss_reports)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.kappa_reports = {int(c): int(n) for c, n in state.get("kappa", {}).items()}
        self.loss_reports = {int(c): int(n) for c, n in state.get("loss", {}).items()}
