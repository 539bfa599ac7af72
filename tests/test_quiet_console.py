"""The console of a run drops the warnings a user cannot act on and keeps Flower's own lines."""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from flwr.common import log

from fltp_flower.flower_processes import QUIET_FLOWER_ENV, quiet_flower_logs

REPO = Path(__file__).resolve().parents[1]


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@pytest.fixture
def flower_log() -> Iterator[_Collect]:
    logger = logging.getLogger("flwr")
    handler, filters = _Collect(), list(logger.filters)
    logger.addHandler(handler)
    try:
        yield handler
    finally:
        logger.removeHandler(handler)
        logger.filters[:] = filters


def test_actor_termination_is_dropped_and_round_lines_kept(flower_log: _Collect) -> None:
    quiet_flower_logs()
    quiet_flower_logs()  # idempotent
    assert sum(type(f).__name__ == "_DropUnactionable" for f in logging.getLogger("flwr").filters) == 1
    log(logging.WARNING, "Manually terminating %s", "ClientAppActor")
    log(logging.INFO, "[ROUND %d/%d]", 1, 5)
    log(logging.INFO, "round %d: selected %s", 1, "6 (top-complexity)")
    assert flower_log.messages == ["[ROUND 1/5]", "round 1: selected 6 (top-complexity)"]


def test_the_strategy_does_not_warn_about_fraction_evaluate(flower_log: _Collect) -> None:
    from fltp_flower.strategies.fltp import FLTPStrategy
    from fltp_flower.strategies.selectors import make_selector

    strategy = FLTPStrategy(make_selector("fltp", num_clients=2, f1=0.5), seed=0, train_config={})
    assert strategy.fraction_evaluate == 0.0  # no federated evaluation all the same
    assert not any("fraction_evaluate" in m for m in flower_log.messages), flower_log.messages


def test_the_makefile_exports_the_quiet_environment() -> None:
    exported = dict(re.findall(r"^export (\w+)=(\S+)$", (REPO / "Makefile").read_text(), re.MULTILINE))
    assert QUIET_FLOWER_ENV["RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO"] == "0"
    for key, value in QUIET_FLOWER_ENV.items():
        assert exported.get(key) == value, key
