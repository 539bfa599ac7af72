"""scripts/same_runs.py on committed round logs: a rerun of one run is the same, another cell's run is not."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO / "experiments"
RERUN = (SMALL / "mixture/small/mix-0.25-0-0.75", SMALL / "mixture-fixed/small/mix-0.25-0-0.75")
OTHER = SMALL / "mixture-fixed/small/mix-0.5-0-0.5"


def _one(folder: Path, seed: int) -> Path:
    logs = sorted(folder.glob(f"seed{seed}-*.mcap"))
    if not logs:
        pytest.skip(f"no committed log in {folder}")
    return logs[0]


def _run(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "scripts/same_runs.py"), *map(str, args)],
                          capture_output=True, text=True, check=False)


def test_a_rerun_is_the_same_run_and_another_cell_is_not() -> None:
    same = _run(_one(RERUN[0], 1), _one(RERUN[1], 1))
    assert same.returncode == 0 and "1 of 1 pairs record the same run" in same.stdout, same.stdout + same.stderr
    assert same.stdout.count(": same") == 5
    other = _run(_one(RERUN[0], 1), _one(OTHER, 1))
    assert other.returncode == 1 and "/fl/round/selection" in other.stdout and "differ at" in other.stdout


def test_round0_groups_runs_of_one_seed_and_numerics() -> None:
    shown = _run("--round0", _one(RERUN[0], 1), _one(RERUN[1], 1), _one(OTHER, 1), _one(OTHER, 2))
    rows = [line.split() for line in shown.stdout.splitlines()[1:] if line.split()[:1] and line.split()[0].isdigit()]
    assert [(r[0], r[2]) for r in rows] == [("1", "3"), ("2", "1")], shown.stdout
    assert "mixture 1, mixture-fixed 2" in shown.stdout
