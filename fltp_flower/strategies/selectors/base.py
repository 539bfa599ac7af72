"""Shared types and pure helpers of the client-selection policies (SPEC §4). No Flower imports.

Clients are stable integer ids (partition ids). A *values* mapping is keyed by value name, then client id,
e.g. ``{"kappa": {0: 3.1, 1: 4.0}, "loss": {0: 2.2}}``. Every helper sorts client ids before any random
choice, so results depend only on (inputs, generator state), never on dict or input order.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

# Value names (keys of a values mapping); "num-examples" matches Flower's MetricRecord convention.
KAPPA = "kappa"  # mean scene complexity of the client, reported once before round 1 (SPEC §5)
LOSS = "loss"  # mean training loss of the client's scenes under the current global model
NLL = "nll"  # mean target-agent NLL under the current global model (FLTP-NLL)
AU = "au"  # mean target-agent aleatoric uncertainty under the current global model (FLTP-AU)
NUM_EXAMPLES = "num-examples"  # K_c, the number of the client's scenes
LOSS_SQ = "loss-sq"  # mean of squared per-scene losses (optional; Oort's exact statistical utility)

Values = Mapping[str, Mapping[int, float]]


def num_selected(f1: float, num_clients: int) -> int:
    """k1 = max(1, floor(f1 * C)) clients selected per round."""
    if not 0.0 < f1 <= 1.0:
        raise ValueError(f"f1 must lie in (0, 1], got {f1}")
    if num_clients < 1:
        raise ValueError(f"the number of clients must be >= 1, got {num_clients}")
    return max(1, math.floor(f1 * num_clients + 1e-9))


def num_candidates(f1: float, f2: float, num_clients: int) -> int:
    """k2 = max(k1, floor(f2 * C)) candidates queried per round by FLTP-NLL / FLTP-AU (requires f2 >= f1)."""
    if not 0.0 < f2 <= 1.0:
        raise ValueError(f"f2 must lie in (0, 1], got {f2}")
    if f2 < f1:
        raise ValueError(f"FLTP-NLL/AU require f2 >= f1, got f1={f1}, f2={f2}")
    return max(num_selected(f1, num_clients), math.floor(f2 * num_clients + 1e-9))


@dataclass(frozen=True)
class Query:
    """What the server must ask before selecting: compute `keys` on each of `clients` (ascending ids)."""

    clients: tuple[int, ...]
    keys: tuple[str, ...]


@dataclass(frozen=True)
class Selection:
    """One round's decision.

    Attributes:
        clients: selected ids in the order they were chosen (stage by stage; top-k in rank order, draws in
            draw order, "take all" and fills in ascending id order within their step).
        rule: client id -> name of the rule that chose it ("uniform", "top-nll", "median-au",
            "top-complexity", "top-loss", "prob-complexity", "prob-loss", "fill-uniform", "power-of-choice",
            "oort-exploit", "oort-explore").
        pool: ascending ids of the clients the decision was taken over.
        values: every value used, by value name then client id (for the round log, SPEC §7).
    """

    clients: tuple[int, ...]
    rule: dict[int, str]
    pool: tuple[int, ...]
    values: dict[str, dict[int, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(set(self.clients)) != len(self.clients) or set(self.clients) != set(self.rule):
            raise ValueError("a selection names each client once, with exactly one rule")


@runtime_checkable
class Selector(Protocol):
    """The protocol the Flower strategy drives every policy through, once per round:

    1. ``q = query(available, known, r, rng)``; when ``q`` is not None, ask ``q.clients`` for ``q.keys``
       under the current global model;
    2. ``sel = select(available, values, r, rng)`` with ``values`` = static values (``requires_static``)
       merged with the query replies (clients that did not reply are simply absent);
    3. after training, ``observe(r, results)`` with the selected clients' train results (loss,
       num-examples): only stateful policies (Oort) use it.
    """

    name: str
    k1: int
    requires_static: tuple[str, ...]

    def query(
        self, available: Sequence[int], known: Values, server_round: int, rng: np.random.Generator
    ) -> Query | None: ...

    def select(
        self, available: Sequence[int], values: Values, server_round: int, rng: np.random.Generator
    ) -> Selection: ...

    def observe(self, server_round: int, results: Values) -> None: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...


class BaseSelector:
    """Defaults: no static values, no query, stateless (`observe` ignores results)."""

    name = "base"
    requires_static: tuple[str, ...] = ()

    def __init__(self, k1: int) -> None:
        if k1 < 1:
            raise ValueError(f"k1 must be >= 1, got {k1}")
        self.k1 = int(k1)

    def query(
        self, available: Sequence[int], known: Values, server_round: int, rng: np.random.Generator
    ) -> Query | None:
        return None

    def select(
        self, available: Sequence[int], values: Values, server_round: int, rng: np.random.Generator
    ) -> Selection:
        raise NotImplementedError

    def observe(self, server_round: int, results: Values) -> None:
        return None

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        return None

    def _target(self, pool: Sequence[int]) -> int:
        """How many to select from `pool`: k1, or all of it when fewer are available."""
        if not pool:
            raise ValueError(f"{self.name}: no available clients to select from")
        return min(self.k1, len(pool))


def sorted_ids(clients: Iterable[int]) -> list[int]:
    """Distinct client ids, ascending."""
    return sorted({int(c) for c in clients})


def finite_values(values: Values, key: str, pool: Sequence[int]) -> dict[int, float]:
    """`values[key]` restricted to `pool`, dropping missing and non-finite entries (failed clients)."""
    given = values.get(key, {})
    members = set(pool)
    out = {int(c): float(v) for c, v in given.items() if int(c) in members and math.isfinite(float(v))}
    return dict(sorted(out.items()))


def top_k(scores: Mapping[int, float], n: int, exclude: Iterable[int] = ()) -> list[int]:
    """The n ids with the largest score (ties: ascending id), skipping `exclude`; fewer if not enough."""
    skip = set(exclude)
    ranked = sorted((c for c in scores if c not in skip), key=lambda c: (-scores[c], c))
    return ranked[: max(n, 0)]


def closest_k(scores: Mapping[int, float], centre: float, n: int) -> list[int]:
    """The n ids with the smallest |score - centre| (ties: ascending id)."""
    ranked = sorted(scores, key=lambda c: (abs(scores[c] - centre), c))
    return ranked[: max(n, 0)]


def uniform_draw(
    pool: Sequence[int], n: int, rng: np.random.Generator, exclude: Iterable[int] = ()
) -> list[int]:
    """n ids uniformly without replacement from ascending `pool` minus `exclude`, in draw order."""
    skip = set(exclude)
    rest = [c for c in sorted_ids(pool) if c not in skip]
    n = min(max(n, 0), len(rest))
    if n == 0:
        return []
    picks = rng.choice(len(rest), size=n, replace=False)
    return [rest[int(i)] for i in picks]


def weighted_draw(
    pool: Sequence[int], weights: Mapping[int, float], n: int, rng: np.random.Generator
) -> list[int]:
    """n ids without replacement, each draw with probability proportional to the remaining weights
    (successive sampling). `pool` ascending; needs at least n positive weights (ValueError otherwise)."""
    ids = sorted_ids(pool)
    w = np.array([max(float(weights.get(c, 0.0)), 0.0) for c in ids], dtype=np.float64)
    if n > int(np.count_nonzero(w)):
        raise ValueError(f"weighted_draw needs {n} positive weights, has {int(np.count_nonzero(w))}")
    out: list[int] = []
    for _ in range(n):
        cum = np.cumsum(w)
        idx = int(np.searchsorted(cum, rng.random() * cum[-1], side="right"))
        idx = min(idx, int(np.flatnonzero(w)[-1]))  # guard against u * total rounding up to total
        out.append(ids[idx])
        w[idx] = 0.0
    return out


def zscores(values: Mapping[int, float]) -> dict[int, float]:
    """(v - mean) / std over the given clients (population std, ddof = 0); all 0 when the values are equal."""
    ids = sorted(values)
    if not ids:
        return {}
    v = np.array([values[c] for c in ids], dtype=np.float64)
    if v.max() == v.min():
        return {c: 0.0 for c in ids}
    z = (v - v.mean()) / v.std()
    return {c: float(x) for c, x in zip(ids, z)}


def build_selection(
    stages: Sequence[tuple[Sequence[int], str]],
    pool: Sequence[int],
    values: Mapping[str, Mapping[int, float]],
) -> Selection:
    """A Selection from (ids, rule) stages in order."""
    clients: list[int] = []
    rule: dict[int, str] = {}
    for ids, name in stages:
        for c in ids:
            clients.append(int(c))
            rule[int(c)] = name
    used = {k: dict(sorted((int(c), float(x)) for c, x in v.items())) for k, v in values.items()}
    return Selection(tuple(clients), rule, tuple(sorted_ids(pool)), used)


def fill_uniform(
    chosen: Sequence[int], pool: Sequence[int], n_total: int, rng: np.random.Generator
) -> list[int]:
    """Uniform draws from `pool` minus `chosen` until `n_total` are chosen in all."""
    return uniform_draw(pool, n_total - len(chosen), rng, exclude=chosen)
