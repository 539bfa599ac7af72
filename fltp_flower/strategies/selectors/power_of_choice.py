"""Power-of-Choice (Cho, Wang, Joshi 2020, "pow-d"): a candidate set A of d clients sampled without
replacement with probability proportional to data size K_c, queried for their local loss under the
current global model; the k1 candidates with the largest loss are selected. Runs every round (round 1
under w_0, as in the paper)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fltp_flower.strategies.selectors.base import (
    LOSS,
    NUM_EXAMPLES,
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
)


class PowerOfChoice(BaseSelector):
    """pow-d with candidate-set size d >= k1. Sizes come from the static "num-examples" values; when any
    available client's size is unknown (or not positive), the candidate set is drawn uniformly instead."""

    name = "power-of-choice"
    requires_static = (NUM_EXAMPLES,)

    def __init__(self, k1: int, d: int) -> None:
        super().__init__(k1)
        if d < k1:
            raise ValueError(f"power-of-choice requires d >= k1, got d={d}, k1={k1}")
        self.d = int(d)

    def query(
        self, available: Sequence[int], known: Values, server_round: int, rng: np.random.Generator
    ) -> Query | None:
        pool = sorted_ids(available)
        sizes = finite_values(known, NUM_EXAMPLES, pool)
        d = min(self.d, len(pool))
        if len(sizes) == len(pool) and all(s > 0 for s in sizes.values()):
            candidates = weighted_draw(pool, sizes, d, rng)
        else:
            candidates = uniform_draw(pool, d, rng)
        return Query(tuple(sorted(candidates)), (LOSS,))

    def select(
        self, available: Sequence[int], values: Values, server_round: int, rng: np.random.Generator
    ) -> Selection:
        pool = sorted_ids(available)
        n = self._target(pool)
        losses = finite_values(values, LOSS, pool)
        chosen = top_k(losses, n)
        filled = fill_uniform(chosen, pool, n, rng)
        return build_selection([(chosen, "power-of-choice"), (filled, "fill-uniform")], pool, {LOSS: losses})
