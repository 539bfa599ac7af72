"""Reuse of recently reported per-client values (e.g. FLTP-DR's losses) instead of querying every client
every round."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from fltp_flower.strategies.selectors.base import sorted_ids


class StaleValueCache:
    """Each client's last reported value with the round it was reported in.

    A value reported in round r0 may be used in round r while r - r0 <= max_staleness; max_staleness = 0
    means every client is queried every round (no reuse).
    """

    def __init__(self, max_staleness: int) -> None:
        if max_staleness < 0:
            raise ValueError(f"max_staleness must be >= 0, got {max_staleness}")
        self.max_staleness = int(max_staleness)
        self._last: dict[int, tuple[int, float]] = {}

    def due(self, available: Sequence[int], server_round: int, required: Iterable[int] = ()) -> list[int]:
        """Ascending ids of the available clients to query in `server_round`: never reported, reported more
        than max_staleness rounds ago, or named in `required` (clients the caller wants fresh)."""
        must = {int(c) for c in required}
        out = []
        for c in sorted_ids(available):
            seen = self._last.get(c)
            if c in must or seen is None or server_round - seen[0] > self.max_staleness:
                out.append(c)
        return out

    def update(self, server_round: int, values: Mapping[int, float]) -> None:
        """Store the values reported in `server_round` (non-finite ones are ignored)."""
        for c, v in values.items():
            if math.isfinite(float(v)):
                self._last[int(c)] = (int(server_round), float(v))

    def values(self, available: Sequence[int]) -> dict[int, float]:
        """The latest stored value of each available client that has one, by ascending id."""
        return {c: self._last[c][1] for c in sorted_ids(available) if c in self._last}

    def age(self, client: int, server_round: int) -> int | None:
        """Rounds since `client` last reported (None when never)."""
        seen = self._last.get(int(client))
        return None if seen is None else int(server_round) - seen[0]

    def state_dict(self) -> dict[str, Any]:
        return {
            "max_staleness": self.max_staleness,
            "last": {str(c): [r, v] for c, (r, v) in sorted(self._last.items())},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.max_staleness = int(state["max_staleness"])
        self._last = {int(c): (int(r), float(v)) for c, (r, v) in state["last"].items()}
