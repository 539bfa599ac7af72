"""Starting and ending local Flower processes from scripts and tests: a quiet environment and log, `--run-config`
text, a local SuperLink on ports of its own, one whole simulation run, and the processes that belong to one
`FLWR_HOME` (found by their environment, ended by PID)."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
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


RAY_ACCEL_VAR = "RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO"


def ray_future_accelerator_default() -> None:
    """Set RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO=0 in this process unless it is set. Run where the ClientApp module is
    imported: in a simulation Flower loads it in the driver once (`vce_api.start_vce`, "Test if ClientApp can be
    loaded") before `RayBackend` calls `ray.init`, which reads the variable at its end (its FutureWarning) and
    hands it to the Ray workers it starts; so a plain `flwr run .` is as quiet as one with QUIET_FLOWER_ENV."""
    os.environ.setdefault(RAY_ACCEL_VAR, QUIET_FLOWER_ENV[RAY_ACCEL_VAR])


def run_config_arg(run_config: dict[str, object]) -> str:
    """`--run-config` text: strings in double quotes, numbers as they are."""
    return " ".join(f'{k}="{v}"' if isinstance(v, str) else f"{k}={v}" for k, v in run_config.items())


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    return free_ports(1)[0]


def free_ports(count: int) -> list[int]:
    """`count` distinct TCP ports on 127.0.0.1 that nothing listens on now (all held open while they are picked)."""
    sockets = [socket.socket() for _ in range(count)]
    try:
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in sockets]
    finally:
        for s in sockets:
            s.close()


def own_local_superlink_env(ports: tuple[int, int] | None = None) -> dict[str, str]:
    """Environment for `flwr run` to start its local SuperLink on free ports (or `ports`: HTTP API, control API)
    instead of 39091/39093 (Flower 1.42 reads these), so it runs beside a study or `make run`."""
    http, control = ports or free_ports(2)
    return {"FLWR_LOCAL_SUPERLINK_HTTP_API_PORT": str(http), "FLWR_LOCAL_CONTROL_API_PORT": str(control)}


def _process_table() -> dict[int, tuple[int, int]]:
    """PID -> (parent PID, start time in clock ticks) of every live process now; zombies (ended, not yet
    collected by their parent) are left out. The start time tells a reused PID."""
    table = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] not in ("Z", "X"):
            table[int(stat.parent.name)] = (int(fields[1]), int(fields[19]))
    return table


def processes_with_home(flwr_home: str | Path) -> list[int]:
    """PIDs whose environment has FLWR_HOME=`flwr_home`, and their descendants (Ray's processes can hide their
    environment: setproctitle may overwrite it), this process and its ancestors not: what runs under that home."""
    return sorted(_home_processes(flwr_home, _process_table()))


def _home_processes(flwr_home: str | Path, table: dict[int, tuple[int, int]]) -> set[int]:
    """`processes_with_home` on the process table `table` (from `_process_table`)."""
    want = f"FLWR_HOME={flwr_home}".encode()
    mine, pid = set(), os.getpid()
    while pid in table and pid not in mine:  # this process and its ancestors
        mine.add(pid)
        pid = table[pid][0]
    roots = []
    for pid in table:
        if pid in mine:
            continue
        try:
            if want in Path(f"/proc/{pid}/environ").read_bytes().split(b"\0"):
                roots.append(pid)
        except OSError:
            continue
    children: dict[int, list[int]] = {}
    for pid, (parent, _) in table.items():
        children.setdefault(parent, []).append(pid)
    found, todo = set(roots), list(roots)
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found and child not in mine:
                found.add(child)
                todo.append(child)
    return found


def stop_processes_with_home(flwr_home: str | Path, timeout_s: float = 10.0, kill: bool = False,
                             tracked: dict[int, int] | None = None) -> list[int]:
    """SIGTERM every process of `flwr_home` (e.g. the local SuperLink `flwr run` left running) and of `tracked`
    (PID -> start time, found by earlier calls; updated: orphans are stopped too); wait up to `timeout_s` for them
    to end; with `kill`, SIGKILL those still there then. Returns the PIDs signalled."""
    tracked = {} if tracked is None else tracked
    table = _process_table()
    tracked.update({pid: table[pid][1] for pid in _home_processes(flwr_home, table)})

    def left() -> list[int]:
        now = _process_table()
        return sorted(pid for pid, start in tracked.items() if pid in now and now[pid][1] == start)

    signalled = left()
    for pid in signalled:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and left():
        time.sleep(0.2)
    for pid in left() if kill else []:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return signalled


def flower_env(flwr_home: str | Path, base: Mapping[str, str] | None = None, own_superlink: bool = True,
               threads: int = 1) -> dict[str, str]:
    """Environment for a Flower process of our own: `base` (default os.environ) with QUIET_FLOWER_ENV, FLWR_HOME,
    OMP_NUM_THREADS, this Python's bin folder first on PATH and, with `own_superlink`, free local SuperLink ports."""
    base = os.environ if base is None else base
    bin_dir = str(Path(sys.executable).parent)
    path = ":".join(part for part in (bin_dir, base.get("PATH", "")) if part)
    env = {**base, **QUIET_FLOWER_ENV, "FLWR_HOME": str(flwr_home), "OMP_NUM_THREADS": str(threads), "PATH": path}
    return {**env, **own_local_superlink_env()} if own_superlink else env


def simulation_command(app: str | Path, run_config: dict[str, object], supernodes: int, ray_cpus: int | None = None,
                       client_cpus: int = 1) -> list[str]:
    """`flwr run APP --stream` of `run_config` on `supernodes` simulated SuperNodes, each ClientApp given
    `client_cpus` CPUs, Ray told of `ray_cpus` CPUs (None: what it finds), with the `flwr` beside this Python."""
    federation = f"num-supernodes={supernodes} client-resources-num-cpus={client_cpus}"
    if ray_cpus is not None:
        federation += f" init-args-num-cpus={ray_cpus}"
    return [str(Path(sys.executable).parent / "flwr"), "run", str(app), "--stream", "--run-config",
            run_config_arg(run_config), "--federation-config", federation]


def run_simulation(command: list[str], env: Mapping[str, str], output_dir: Path, timeout_s: float = 4 * 3600,
                   wait_s: float = 300.0) -> Path:
    """Run a `simulation_command` (stdout dropped) under `env`'s FLWR_HOME, wait up to `wait_s` for the new run's
    `final_model.pt` under `output_dir` (`flwr run --stream` may return before the ServerApp has written it), end
    the processes of that home (the local SuperLink), and return the new run folder (run folders already in
    `output_dir` are never taken). CalledProcessError when `flwr run` fails; RuntimeError when no new finished
    run folder appears."""
    before = set(output_dir.glob("*"))

    def finished() -> list[Path]:
        return sorted(p.parent for p in output_dir.glob("*/final_model.pt") if p.parent not in before)

    try:
        subprocess.run(command, env=dict(env), check=True, stdout=subprocess.DEVNULL, timeout=timeout_s)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and not finished():
            time.sleep(1)
    finally:
        stop_processes_with_home(env["FLWR_HOME"])
    done = finished()
    if not done:
        raise RuntimeError(f"no new finished run under {output_dir} (no final_model.pt after {wait_s:.0f} s)")
    return done[-1]
