"""Starting and ending local Flower processes from scripts and tests: a quiet environment and log, `--run-config`
text, a local SuperLink on ports of its own, and the processes that belong to one `FLWR_HOME` (found by their
environment, ended by PID)."""

from __future__ import annotations

import logging
import os
import signal
import socket
import time
from pathlib import Path

QUIET_FLOWER_ENV = {
    "FLWR_TELEMETRY_ENABLED": "0",
    "FLWR_DISABLE_UPDATE_CHECK": "1",
    "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1",  # else the SuperLink `uv sync`s torch per run
    # Ray's future default (no CUDA_VISIBLE_DEVICES="" for actors without GPUs); silences its FutureWarning
    "RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO": "0",
}

# Flower log lines that ask nothing of the user: the simulation ending its Ray actors.
UNACTIONABLE_FLOWER_LOGS = ("Manually terminating ClientAppActor",)


class _DropUnactionable(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not any(record.getMessage().startswith(text) for text in UNACTIONABLE_FLOWER_LOGS)


def quiet_flower_logs() -> None:
    """Drop UNACTIONABLE_FLOWER_LOGS from Flower's logger in this process (idempotent)."""
    logger = logging.getLogger("flwr")
    if not any(isinstance(f, _DropUnactionable) for f in logger.filters):
        logger.addFilter(_DropUnactionable())


def run_config_arg(run_config: dict[str, object]) -> str:
    """`--run-config` text: strings in double quotes, numbers as they are."""
    return " ".join(f'{k}="{v}"' if isinstance(v, str) else f"{k}={v}" for k, v in run_config.items())


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def own_local_superlink_env() -> dict[str, str]:
    """Environment for `flwr run` to start its local SuperLink on free ports instead of 39091/39093 (Flower 1.42
    reads these), so it runs beside a study or `make run`."""
    return {"FLWR_LOCAL_SUPERLINK_HTTP_API_PORT": str(free_port()), "FLWR_LOCAL_CONTROL_API_PORT": str(free_port())}


def processes_with_home(flwr_home: str | Path) -> list[int]:
    """PIDs (not this process) whose environment has FLWR_HOME=`flwr_home`: what runs under that home started."""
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


def stop_processes_with_home(flwr_home: str | Path, timeout_s: float = 10.0) -> list[int]:
    """SIGTERM every process of `flwr_home` (e.g. the local SuperLink `flwr run` left running); wait up to
    `timeout_s` for them to end. Returns the PIDs signalled."""
    pids = processes_with_home(flwr_home)
    for pid in pids:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and processes_with_home(flwr_home):
        time.sleep(0.2)
    return pids
