"""Runs the real app with `flwr run` (local SuperLink, simulation engine) in an isolated Flower home, on free
ports of its own (so a study or `make run` on the default 39091 does not get in the way), and stops the
SuperLink it started, by PID, afterwards."""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from fltp_flower.flower_processes import (
    flower_env,
    processes_with_home,
    simulation_command,
    stop_processes_with_home,
)

REPO = Path(__file__).resolve().parents[2]


class FlowerRunner:
    """`run(**run_config)` -> the run's output folder (one folder per call, under runs_home)."""

    def __init__(self, root: Path, data_home: Path) -> None:
        self.flwr_home = root / "flwr-home"
        self.runs_home = root / "runs"
        self.env = flower_env(self.flwr_home, base={**os.environ, "FLTP_DATA_HOME": str(data_home),
                                                    "FLTP_RUNS_HOME": str(self.runs_home)})

    def command(self, num_supernodes: int, **run_config: object) -> list[str]:
        return simulation_command(REPO, run_config, num_supernodes)

    def processes(self, name: str) -> list[int]:
        """PIDs of our processes (FLWR_HOME = ours) whose command line contains `name`."""
        out = []
        for pid in processes_with_home(self.flwr_home):
            try:
                if name in Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode():
                    out.append(pid)
            except OSError:
                continue
        return out

    def run(self, num_supernodes: int, timeout: float = 600, **run_config: object) -> tuple[Path, str]:
        before = set(self.runs_home.glob("*")) if self.runs_home.exists() else set()
        cmd = self.command(num_supernodes, **run_config)
        proc = subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=timeout, check=False)
        log = proc.stdout + proc.stderr
        assert proc.returncode == 0, log[-4000:]
        if run_config.get("resume"):  # a resumed run writes into the folder it resumes
            out = Path(str(run_config["resume"]))
        else:
            new = sorted(set(self.runs_home.glob("*")) - before)
            assert len(new) == 1, f"expected one new run folder, got {new}\n{log[-3000:]}"
            out = new[0]
        deadline = time.time() + 180  # `flwr run --stream` can return before the run ends: wait for its outputs
        while not (out / "final_model.pt").exists() and time.time() < deadline:
            time.sleep(1.0)
        return out, log

    def stop(self) -> None:
        stop_processes_with_home(self.flwr_home)


@pytest.fixture(scope="session")
def flower(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FlowerRunner]:
    root = tmp_path_factory.mktemp("flower")
    runner = FlowerRunner(root, root / "data")
    try:
        yield runner
    finally:
        runner.stop()
