"""Complexity + loss selectors: FLTP-DR deterministic / probabilistic (SPEC §4, paper Algorithm 4) and the
baselines High Loss and High Rank + Random.

Values used: "kappa" (κ̄_c, static, reported once before round 1) and "loss" (L_c(w_{r-1}), queried each
round, including round 1 under w_0). A client missing a value (failed to reply) takes no part in the rule
that needs it; shortfalls are filled uniformly ("fill-uniform").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from fltp_flower.strategies.selectors.base import (
    KAPPA,
    LOSS,
    BaseSelector,
    Query,
    Selection,
    Values,
    build_selection,
    fill_uniform,
    finite_values,
    sorted_ids,
    top_k,
    uniform_draw,
    weighted_draw,
    zscores,
)
from fltp_flower.strategies.selectors.stale import StaleValueCache


class _ComplexityLoss(BaseSelector):
    """ν clients by complexity, k1 - ν by loss. With `max_staleness`, losses are reused for up to that many
    rounds (StaleValueCache); the clients selected in the previous round are always re-queried, since
    training on them moved the global model most towards their data."""

    requires_static: tuple[str, ...] = (KAPPA,)

    def __init__(self, k1: int, nu: int, max_staleness: int | None = None) -> None:
        super().__init__(k1)
        if not 0 <= nu <= k1:
            raise ValueError(f"{self.name} requires 0 <= nu <= k1, got nu={nu}, k1={k1}")
        self.nu = int(nu)
        self.cache = None if max_staleness is None else StaleValueCache(max_staleness)
        self._last_selected: tuple[int, ...] = ()

    def query(
        self, available: Sequence[int], known: Values, server_round: int, rng: np.random.Generator
    ) -> Query | None:
        """Every available client's loss (only the stale ones with a cache); none when ν = k1."""
        if self.nu >= self.k1:
            return None
        pool = sorted_ids(available)
        if self.cache is not None:
            pool = self.cache.due(pool, server_round, required=self._last_selected)
        return Query(tuple(pool), (LOSS,)) if pool else None

    def _losses(self, pool: list[int], values: Values, server_round: int) -> dict[str, dict[int, float]]:
        """{"loss": losses to use} (plus "loss-age" in rounds when reused from the cache)."""
        fresh = finite_values(values, LOSS, pool)
        if self.cache is None:
            return {LOSS: fresh}
        self.cache.update(server_round, fresh)
        used = self.cache.values(pool)
        return {LOSS: used, "loss-age": {c: float(self.cache.age(c, server_round) or 0) for c in used}}

    def select(
        self, available: Sequence[int], values: Values, server_round: int, rng: np.random.Generator
    ) -> Selection:
        pool = sorted_ids(available)
        n = self._target(pool)
        nu = min(self.nu, n)
        kappa = finite_values(values, KAPPA, pool) if nu > 0 else {}
        used = {KAPPA: kappa, **(self._losses(pool, values, server_round) if n > nu else {LOSS: {}})}
        selection = self._choose(pool, n, nu, kappa, used, rng)
        self._last_selected = selection.clients
        return selection

    def _choose(
        self,
        pool: list[int],
        n: int,
        nu: int,
        kappa: dict[int, float],
        used: dict[str, dict[int, float]],
        rng: np.random.Generator,
    ) -> Selection:
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        return {
            "last_selected": list(self._last_selected),
            "cache": None if self.cache is None else self.cache.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self._last_selected = tuple(int(c) for c in state["last_selected"])
        if self.cache is not None and state.get("cache") is not None:
            self.cache.load_state_dict(state["cache"])


class DRDeterministic(_ComplexityLoss):
    """FLTP-DR: L^κ = the ν largest κ̄_c; L^loss = the k1 - ν largest L_c among the rest
    (ties: ascending id)."""

    name = "fltp-dr"

    def _choose(
        self,
        pool: list[int],
        n: int,
        nu: int,
        kappa: dict[int, float],
        used: dict[str, dict[int, float]],
        rng: np.random.Generator,
    ) -> Selection:
        by_kappa = top_k(kappa, nu)
        fill_kappa = fill_uniform(by_kappa, pool, nu, rng)
        chosen = by_kappa + fill_kappa
        by_loss = top_k(used[LOSS], n - nu, exclude=chosen)
        fill_loss = fill_uniform(chosen + by_loss, pool, n, rng)
        stages = [
            (by_kappa, "top-complexity"),
            (fill_kappa, "fill-uniform"),
            (by_loss, "top-loss"),
            (fill_loss, "fill-uniform"),
        ]
        return build_selection(stages, pool, used)


class HighLoss(DRDeterministic):
    """High Loss baseline = FLTP-DR with ν = 0: the k1 largest L_c under the global model."""

    name = "high-loss"
    requires_static = ()

    def __init__(self, k1: int, max_staleness: int | None = None) -> None:
        super().__init__(k1, nu=0, max_staleness=max_staleness)


def _positive_weights(z: Mapping[int, float], among: Sequence[int]) -> dict[int, float]:
    """max(z, 0) for the clients in `among` whose z-score is positive, by ascending id."""
    members = set(among)
    return {c: z[c] for c in sorted(z) if c in members and z[c] > 0.0}


class DRProbabilistic(_ComplexityLoss):
    """FLTP-DR, probabilistic: z-score κ̄ and L over all available clients (population std; a zero std gives
    all-zero z); draw ν without replacement with p ∝ max(z^κ, 0), then k1 - ν from the rest with
    p ∝ max(z^loss, 0) renormalised. A stage with fewer positive-weight clients than it must supply takes
    all of them (ascending id) and fills the remainder uniformly from the clients left."""

    name = "fltp-dr-prob"

    def _choose(
        self,
        pool: list[int],
        n: int,
        nu: int,
        kappa: dict[int, float],
        used: dict[str, dict[int, float]],
        rng: np.random.Generator,
    ) -> Selection:
        z_kappa, z_loss = zscores(kappa), zscores(used[LOSS])
        stages: list[tuple[list[int], str]] = []
        chosen: list[int] = []
        for z, count, name in ((z_kappa, nu, "prob-complexity"), (z_loss, n - nu, "prob-loss")):
            rest = [c for c in pool if c not in set(chosen)]
            weights = _positive_weights(z, rest)
            if len(weights) >= count:
                drawn, filled = weighted_draw(sorted(weights), weights, count, rng), []
            else:
                drawn = sorted(weights)
                filled = uniform_draw(rest, count - len(drawn), rng, exclude=drawn)
            stages += [(drawn, name), (filled, "fill-uniform")]
            chosen += drawn + filled
        used = {**used, "z-kappa": z_kappa, "z-loss": z_loss}
        return build_selection(stages, pool, used)


class HighRankRandom(BaseSelector):
    """High Rank + Random baseline: the ν largest κ̄_c (ties: ascending id), the rest uniformly. No query."""

    name = "high-rank-random"
    requires_static = (KAPPA,)

    def __init__(self, k1: int, nu: int) -> None:
        super().__init__(k1)
        if not 0 <= nu <= k1:
            raise ValueError(f"{self.name} requires 0 <= nu <= k1, got nu={nu}, k1={k1}")
        self.nu = int(nu)

    def select(
        self, available: Sequence[int], values: Values, server_round: int, rng: np.random.Generator
    ) -> Selection:
        pool = sorted_ids(available)
        n = self._target(pool)
        kappa = finite_values(values, KAPPA, pool)
        by_kappa = top_k(kappa, min(self.nu, n))
        rest = fill_uniform(by_kappa, pool, n, rng)
        return build_selection([(by_kappa, "top-complexity"), (rest, "uniform")], pool, {KAPPA: kappa})
