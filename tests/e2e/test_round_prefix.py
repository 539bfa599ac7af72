"""A run's first R rounds do not depend on how many rounds it has in all: the learning rate is constant and no
selection rule looks at `num-server-rounds`. The `fleet` pilot relies on it (docs/preregistration.md §4): its
R = 24 runs' evaluations at rounds 16 and 20 stand for runs of R = 16 and 20."""

from __future__ import annotations

import pytest

from fltp_flower.recording.mcap_log import read_log

pytestmark = pytest.mark.slow
CONFIG = {"strategy": "fltp-dr", "f1": 0.67, "nu": 1, "seed": 3, "data": "synthetic:tiny", "val-size": 12,
          "batch-size": 16, "eval-interval": 1, "loss-sample": 4}


def _by_round(log: dict, topic: str, field: str) -> dict[int, object]:
    return {m["round"]: m[field] for m in log[topic]}


def test_the_first_rounds_of_a_longer_run_are_the_shorter_run(flower) -> None:
    short, _ = flower.run(3, **{**CONFIG, "num-server-rounds": 2})
    long, _ = flower.run(3, **{**CONFIG, "num-server-rounds": 3})
    a, b = read_log(short / "rounds.mcap"), read_log(long / "rounds.mcap")
    picks_a, picks_b = (_by_round(x, "/fl/round/selection", "selected") for x in (a, b))
    evals_a, evals_b = (_by_round(x, "/fl/round/eval", "metrics") for x in (a, b))
    assert sorted(picks_a) == [1, 2] and sorted(picks_b) == [1, 2, 3]
    assert {r: picks_b[r] for r in (1, 2)} == picks_a
    assert sorted(evals_a) == [0, 1, 2] and sorted(evals_b) == [0, 1, 2, 3]
    for r in (0, 1, 2):
        assert evals_b[r] == evals_a[r], f"round {r}"  # exactly: same seeds, same order of work
    assert evals_b[3] != evals_b[2]  # the third round trained: the comparison above is not of frozen models
