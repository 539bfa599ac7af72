"""Oort (Lai et al., OSDI 2021) statistical-utility selection, after Plato's example
(TL-System/plato examples/client_selection/oort), without the system-speed terms.

Implemented:
- Statistical utility, updated from each trained client's report (`observe`): Plato's
  U_c = K_c * sqrt(mean of squared per-scene losses) when "loss-sq" is reported, else U_c = K_c * loss_c
  (only the mean loss is known; |mean| is the lower bound of that root-mean-square).
- Score at selection time: U_c + sqrt(w * ln r / r_c), r_c = the last round c trained, w = 0.1 (Oort's
  temporal-uncertainty / staleness bonus; Plato adds it once at update time, Oort at selection time).
- Exploration factor ε_r = max(ε_min, ε_0 * decay^(r-1)) (Oort/FedScale defaults 0.9, 0.98, 0.3;
  Plato's constant 0.3 is ε_0 = ε_min = 0.3).
- Round 1: everything is exploration. Round r >= 2: n_exploit = max(ceil((1 - ε_r) n), n - #unexplored),
  at most #explored (not blacklisted); cut-off = the n_exploit-th largest score * cut_off (0.95; for a
  negative score s - (1 - cut_off)|s|); n_exploit drawn without replacement from the clients at or above
  the cut-off with p ∝ max(score, 0) ("oort-exploit"; if too few are positive: all positive ones, then
  the next by score); the remaining slots uniformly from the unexplored clients ("oort-explore"), then
  uniformly from the rest ("fill-uniform").
- Optional blacklist: a client that has trained `blacklist_num` times is never exploited (Plato: 10;
  default here None = off, since with k1/C = 0.3 nearly every client would be blacklisted early).
Omitted: the system utility (duration penalty (T/t_c)^α), the pacer that adapts T, FedScale's clipping
of utilities at a quantile, and speed-prioritised exploration (Plato explores uniformly too).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from fltp_flower.strategies.selectors.base import (
    LOSS,
    LOSS_SQ,
    NUM_EXAMPLES,
    BaseSelector,
    Selection,
    Values,
    build_selection,
    fill_uniform,
    sorted_ids,
    uniform_draw,
    weighted_draw,
)


class OortUtility(BaseSelector):
    """Oort exploitation/exploration over statistical utility; state is fed by `observe` after training."""

    name = "oort"

    def __init__(
        self,
        k1: int,
        exploration_factor: float = 0.9,
        exploration_decay: float = 0.98,
        min_exploration: float = 0.3,
        cut_off: float = 0.95,
        staleness_weight: float = 0.1,
        blacklist_num: int | None = None,
    ) -> None:
        super().__init__(k1)
        if not 0.0 <= min_exploration <= exploration_factor <= 1.0:
            raise ValueError("oort requires 0 <= min_exploration <= exploration_factor <= 1")
        if not 0.0 < exploration_decay <= 1.0 or not 0.0 < cut_off <= 1.0 or staleness_weight < 0.0:
            raise ValueError(
                "oort requires 0 < exploration_decay <= 1, 0 < cut_off <= 1, staleness_weight >= 0"
            )
        self.exploration_factor, self.exploration_decay = exploration_factor, exploration_decay
        self.min_exploration, self.cut_off, self.staleness_weight = min_exploration, cut_off, staleness_weight
        self.blacklist_num = blacklist_num
        self.utility: dict[int, float] = {}
        self.last_round: dict[int, int] = {}
        self.times_trained: dict[int, int] = {}

    def exploration(self, server_round: int) -> float:
        """ε_r = max(ε_min, ε_0 * decay^(r-1))."""
        return max(
            self.min_exploration, self.exploration_factor * self.exploration_decay ** (server_round - 1)
        )

    def observe(self, server_round: int, results: Values) -> None:
        """Record the trained clients' statistical utility from their "loss", "num-examples" (1 when
        missing) and optional "loss-sq"; clients with a non-finite utility are ignored."""
        losses, sizes, squares = (
            results.get(LOSS, {}),
            results.get(NUM_EXAMPLES, {}),
            results.get(LOSS_SQ, {}),
        )
        for c, loss in losses.items():
            c, loss = int(c), float(loss)
            size = float(sizes.get(c, 1.0))
            sq = squares.get(c)
            utility = size * math.sqrt(float(sq)) if sq is not None else size * loss
            if not math.isfinite(utility):
                continue
            self.utility[c] = utility
            self.last_round[c] = int(server_round)
            self.times_trained[c] = self.times_trained.get(c, 0) + 1

    def scores(self, clients: Sequence[int], server_round: int) -> dict[int, float]:
        """Utility plus staleness bonus of the explored `clients`."""
        log_r = math.log(max(server_round, 1))
        return {
            c: self.utility[c] + math.sqrt(self.staleness_weight * log_r / self.last_round[c])
            for c in sorted_ids(clients)
            if c in self.utility
        }

    def select(
        self, available: Sequence[int], values: Values, server_round: int, rng: np.random.Generator
    ) -> Selection:
        pool = sorted_ids(available)
        n = self._target(pool)
        unexplored = [c for c in pool if c not in self.utility]
        eligible = [c for c in pool if c in self.utility and not self._blacklisted(c)]
        score = self.scores(eligible, server_round)
        exploit: list[int] = []
        if server_round > 1 and eligible:
            want = max(math.ceil(round((1.0 - self.exploration(server_round)) * n, 9)), n - len(unexplored))
            exploit = self._exploit(score, min(want, len(eligible)), rng)
        explore = uniform_draw(unexplored, n - len(exploit), rng)
        filled = fill_uniform(exploit + explore, pool, n, rng)
        stages = [(exploit, "oort-exploit"), (explore, "oort-explore"), (filled, "fill-uniform")]
        return build_selection(stages, pool, {"utility": score})

    def _exploit(self, score: dict[int, float], count: int, rng: np.random.Generator) -> list[int]:
        if count <= 0:
            return []
        ranked = sorted(score, key=lambda c: (-score[c], c))
        pivot = score[ranked[count - 1]]
        threshold = pivot - (1.0 - self.cut_off) * abs(pivot)
        above = [c for c in ranked if score[c] >= threshold]
        weights = {c: score[c] for c in above if score[c] > 0.0}
        if len(weights) >= count:
            return weighted_draw(sorted(weights), weights, count, rng)
        taken = [c for c in ranked if c in weights]
        return taken + [c for c in ranked if c not in weights][: count - len(taken)]

    def _blacklisted(self, client: int) -> bool:
        return self.blacklist_num is not None and self.times_trained.get(client, 0) >= self.blacklist_num

    def state_dict(self) -> dict[str, Any]:
        return {
            "utility": {str(c): u for c, u in sorted(self.utility.items())},
            "last_round": {str(c): r for c, r in sorted(self.last_round.items())},
            "times_trained": {str(c): t for c, t in sorted(self.times_trained.items())},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.utility = {int(c): float(u) for c, u in state["utility"].items()}
        self.last_round = {int(c): int(r) for c, r in state["last_round"].items()}
        self.times_trained = {int(c): int(t) for c, t in state["times_trained"].items()}
