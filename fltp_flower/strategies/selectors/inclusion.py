"""Inclusion probabilities π_c of one round's selection rule, for importance-weighted (Hájek) aggregation.

π_c is the probability that the rule, given the round's values, selects client c. It is exact where that is
cheap — 1 for a selection made by deterministic rules only (top-k: the same for every generator state), k/n
for k uniform draws among n (after an optional deterministic top-k stage) — and otherwise estimated by
replaying the rule `replays` times (≥ 2,000) on a copy of the selector with a generator of its own, so the
round's own generator is never touched.

Rules that draw their candidates before they see the candidates' values (FLTP-NLL / FLTP-AU with
k2 < C, Power-of-Choice) have no computable π: whether c is chosen depends on the values of clients that were
never asked. `supports_inclusion` says which selectors have one.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import numpy as np

from fltp_flower.strategies.selectors.base import BaseSelector, Selection, Values

DETERMINISTIC_RULES = frozenset({"top-complexity", "top-loss", "top-nll", "median-au"})
UNIFORM_RULE = "uniform"
MIN_REPLAYS = 2000
_NO_INCLUSION = ("fltp-nll", "fltp-au", "power-of-choice")


def supports_inclusion(selector: BaseSelector, num_available: int | None = None) -> bool:
    """Whether π_c can be computed for `selector`'s selections (see the module docstring): always, except
    for rules that draw a candidate pool smaller than the `num_available` clients (unknown: not computable)."""
    if selector.name not in _NO_INCLUSION:
        return True
    pool = getattr(selector, "k2", None) or getattr(selector, "d", None)
    return num_available is not None and pool is not None and pool >= num_available


def inclusion(
    selector: BaseSelector,
    selection: Selection,
    available: Sequence[int],
    values: Values,
    server_round: int,
    seed: int,
    replays: int = MIN_REPLAYS,
) -> tuple[dict[int, float], str]:
    """(π_c for every client of the selection's pool, how it was obtained: "exact" or "replay-<n>").

    Args:
        selection: the round's selection made by `selector` from `available` with `values`.
        seed: seeds the replay generator (derive it from the run seed and the round, never the round's rng).
        replays: number of replays when no exact formula applies (at least MIN_REPLAYS).
    """
    rules = set(selection.rule.values())
    chosen, pool = selection.clients, selection.pool
    if rules != {UNIFORM_RULE} and not supports_inclusion(selector, len(pool)):
        raise ValueError(f"{selector.name}: inclusion probabilities are not computable when its candidates are "
                         f"drawn from the pool before their values are known")
    if rules <= DETERMINISTIC_RULES:
        return {c: 1.0 if c in selection.rule else 0.0 for c in pool}, "exact"
    if rules <= DETERMINISTIC_RULES | {UNIFORM_RULE} and _uniform_is_last(selection):
        fixed = {c for c in chosen if selection.rule[c] != UNIFORM_RULE}
        share = (len(chosen) - len(fixed)) / (len(pool) - len(fixed))
        return {c: 1.0 if c in fixed else share for c in pool}, "exact"
    n = max(int(replays), MIN_REPLAYS)
    twin = copy.deepcopy(selector)  # select() may touch caches; the real selector stays as it was
    rng = np.random.default_rng(seed)
    counts = dict.fromkeys(pool, 0)
    for _ in range(n):
        for c in twin.select(available, values, server_round, rng).clients:
            counts[c] += 1
    return {c: counts[c] / n for c in pool}, f"replay-{n}"


def _uniform_is_last(selection: Selection) -> bool:
    """The uniform draws come after every deterministic pick (so they are drawn from a fixed remainder)."""
    kinds = [selection.rule[c] == UNIFORM_RULE for c in selection.clients]
    return kinds == sorted(kinds)


def hajek_weights(num_examples: Sequence[float], pi: Sequence[float]) -> list[float]:
    """K_c / π_c per update (normalised by the aggregation): the Hájek weights. π_c must be in (0, 1]."""
    out = []
    for k, p in zip(num_examples, pi, strict=True):
        if not 0.0 < p <= 1.0:
            raise ValueError(f"an inclusion probability must lie in (0, 1], got {p}")
        out.append(float(k) / float(p))
    return out
