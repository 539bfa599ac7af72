"""The ServerApp killed mid-run (SIGKILL of the simulation process after round 2's checkpoint) and resumed with
`resume=<run folder>` ends with the same selections and the same final weights as an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch

from fltp_flower.recording.mcap_log import read_log

pytestmark = pytest.mark.slow
CONFIG = {"strategy": "fltp-dr-prob", "f1": 0.67, "nu": 1, "seed": 5, "data": "synthetic:tiny", "val-size": 18,
          "batch-size": 16, "num-server-rounds": 3, "eval-interval": 3}


def _selections(out: Path) -> dict[int, list[int]]:
    return {m["round"]: m["selected"] for m in read_log(out / "rounds.mcap")["/fl/round/selection"]}


def _checkpoint_round(out: Path) -> int:
    try:
        return int(torch.load(out / "checkpoint.pt", weights_only=False)["round"])
    except (OSError, EOFError, RuntimeError, KeyError):
        return -1


def _kill_after_round(flower, upto: int, timeout: float = 600) -> Path:
    before = set(flower.runs_home.glob("*")) if flower.runs_home.exists() else set()
    proc = subprocess.Popen(flower.command(3, **CONFIG), env=flower.env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline, out = time.time() + timeout, None
    try:
        while time.time() < deadline:
            new = sorted(set(flower.runs_home.glob("*")) - before) if flower.runs_home.exists() else []
            if new and _checkpoint_round(out := new[0]) >= upto:
                break
            assert proc.poll() is None, "the run ended before it could be killed"
            time.sleep(0.3)
        assert out is not None and _checkpoint_round(out) == upto, "did not reach the round to kill after"
        for pid in flower.processes("flwr-simulation"):  # the process running the ServerApp
            os.kill(pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    for pid in flower.processes("ray"):  # the killed run's Ray workers
        os.kill(pid, signal.SIGKILL)
    return out


def test_resumed_run_matches_uninterrupted(flower) -> None:
    reference, _ = flower.run(3, **CONFIG)
    killed = _kill_after_round(flower, upto=2)
    assert not (killed / "final_model.pt").exists()
    torn = read_log(killed / "rounds.mcap")
    assert sorted(m["round"] for m in torn["/fl/round/selection"])[:2] == [1, 2]
    _, text = flower.run(3, resume=str(killed), **CONFIG)
    assert "resuming" in text and "after round 2" in text
    assert _selections(killed) == _selections(reference)
    log = read_log(killed / "rounds.mcap")
    assert "__torn__" not in log
    assert [m["round"] for m in log["/fl/round/train"]] == [1, 2, 3]  # each round once, none lost or repeated
    a = torch.load(reference / "final_model.pt")
    b = torch.load(killed / "final_model.pt")
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
