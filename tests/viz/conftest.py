"""Fixtures of the viz tests: the fake runs of `viz_fake_runs`."""

from __future__ import annotations

from pathlib import Path

import pytest
from viz_fake_runs import SEEDS, STRATEGIES, write_run


@pytest.fixture(scope="session")
def runs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("runs")
    return [write_run(root / f"{s}-seed{seed}", s, seed) for s in STRATEGIES for seed in SEEDS]
