"""Runs the real app with `flwr run` (local SuperLink, simulation engine) in an isolated Flower home, and
stops the SuperLink it started, by PID, afterwards."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LOCAL_SUPERLINK_PORT = 39091


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _processes_with_home(flwr_home: Path) -> list[int]:
    """PIDs of processes whose environment has FLWR_HOME=flwr_home (the ones our runs started)."""
    want = f"FLWR_HOME={flwr_home}".encode()
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            if want in (proc / "environ").read_bytes().split(b"\0"):
                pids.append(int(proc.name))
        except OSError:
            continue
    return pids


class FlowerRunner:
    """`run(**run_config)` -> the run's output folder (one folder per call, under runs_home)."""

    def __init__(self, root: Path, data_home: Path) -> None:
        self.flwr_home = root / "flwr-home"
        self.runs_home = root / "runs"
        self.env = {**os.environ, "FLWR_HOME": str(self.flwr_home), "FLTP_DATA_HOME": str(data_home),
                    "FLTP_RUNS_HOME": str(self.runs_home), "FLWR_TELEMETRY_ENABLED": "0",
                    "FLWR_DISABLE_UPDATE_CHECK": "1", "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1",
                    "OMP_NUM_THREADS": "1"}

    def command(self, num_supernodes: int, **run_config: object) -> list[str]:
        overrides = " ".join(f'{k}="{v}"' if isinstance(v, str) else f"{k}={v}" for k, v in run_config.items())
        return [str(Path(sys.executable).parent / "flwr"), "run", str(REPO), "--stream", "--run-config", overrides,
                "--federation-config", f"num-supernodes={num_supernodes} client-resources-num-cpus=1"]

    def processes(self, name: str) -> list[int]:
        """PIDs of our processes (FLWR_HOME = ours) whose command line contains `name`."""
        out = []
        for pid in _processes_with_home(self.flwr_home):
            try:
                if name in Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode():
                    out.append(pid)
            except OSError:
                continue
        return out

    def run(self, num_supernodes: int, timeout: float = 600, **run_config: object) -> tuple[Path, str]:
        before = set(self.runs_home.glob("*")) if self.runs_home.exists() else set()
        cmd = self.command(num_supernodes, **run_config)
        proc = subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=timeout)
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
        pids = _processes_with_home(self.flwr_home)
        for pid in pids:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.time() + 10
        while time.time() < deadline and _processes_with_home(self.flwr_home):
            time.sleep(0.2)


@pytest.fixture(scope="session")
def flower(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FlowerRunner]:
    if _port_open(LOCAL_SUPERLINK_PORT):
        pytest.fail(f"a local SuperLink already listens on 127.0.0.1:{LOCAL_SUPERLINK_PORT}; stop it first "
                    "(these tests start and stop their own)")
    root = tmp_path_factory.mktemp("flower")
    runner = FlowerRunner(root, root / "data")
    try:
        yield runner
    finally:
        runner.stop()
