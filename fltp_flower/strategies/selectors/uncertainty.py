"""FLTP (uniform) and the uncertainty-aware selectors FLTP-NLL / FLTP-AU (SPEC §4, paper Algorithms 2-3)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fltp_flower.strategies.selectors.base import (
    AU,
    NLL,
    BaseSelector,
    Query,
    Selection,
    Values,
    build_selection,
    closest_k,
    fill_uniform,
    finite_values,
    sorted_ids,
    top_k,
    uniform_draw,
)


class Random(BaseSelector):
    """FLTP / Random: k1 clients uniformly without replacement from all available clients."""

    name = "fltp"

    def select(
        self, available: Sequence[int], values: Values, server_round: int, rng: np.random.Generator
    ) -> Selection:
        pool = sorted_ids(available)
        return build_selection([(uniform_draw(pool, self._target(pool), rng), "uniform")], pool, {})


class _PoolThenRank(BaseSelector):
    """Round 1: k1 uniformly. Round r >= 2: a uniform candidate pool of k2, queried for `key`; then k1 of
    the candidates by the subclass's rule. The candidates are the clients whose value is given (a queried
    client that failed to reply drops out); if fewer than k1 replied, the rest is filled uniformly."""

    key = ""
    rule_name = ""

    def __init__(self, k1: int, k2: int) -> None:
        super().__init__(k1)
        if k2 < k1:
            raise ValueError(f"{self.name} requires k2 >= k1 (f2 >= f1), got k1={k1}, k2={k2}")
        self.k2 = int(k2)

    def candidates(self, available: Sequence[int], server_round: int, rng: np.random.Generator) -> list[int]:
        """The round's candidate pool C_r (ascending ids): k2 uniformly; empty in round 1 (no query)."""
        if server_round <= 1:
            return []
        return sorted(uniform_draw(available, self.k2, rng))

    def query(
        self, available: Sequence[int], known: Values, server_round: int, rng: np.random.Generator
    ) -> Query | None:
        pool = self.candidates(available, server_round, rng)
        return Query(tuple(pool), (self.key,)) if pool else None

    def select(
        self, available: Sequence[int], values: Values, server_round: int, rng: np.random.Generator
    ) -> Selection:
        pool = sorted_ids(available)
        n = self._target(pool)
        if server_round <= 1:
            return build_selection([(uniform_draw(pool, n, rng), "uniform")], pool, {})
        scores = finite_values(values, self.key, pool)
        chosen = self._rank(scores, n)
        filled = fill_uniform(chosen, pool, n, rng)
        return build_selection([(chosen, self.rule_name), (filled, "fill-uniform")], pool, {self.key: scores})

    def _rank(self, scores: dict[int, float], n: int) -> list[int]:
        raise NotImplementedError


class FLTP_NLL(_PoolThenRank):
    """FLTP-NLL: the k1 candidates with the largest mean NLL (ties: ascending id)."""

    name = "fltp-nll"
    key = NLL
    rule_name = "top-nll"

    def _rank(self, scores: dict[int, float], n: int) -> list[int]:
        return top_k(scores, n)


class FLTP_AU(_PoolThenRank):
    """FLTP-AU: m = median of the candidates' mean AU (mean of the two middle values for an even count);
    the k1 candidates with the smallest |v - m| (ties: ascending id)."""

    name = "fltp-au"
    key = AU
    rule_name = "median-au"

    def _rank(self, scores: dict[int, float], n: int) -> list[int]:
        if not scores:
            return []
        return closest_k(scores, float(np.median(list(scores.values()))), n)
