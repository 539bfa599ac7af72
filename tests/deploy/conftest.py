"""Harnesses for the deployment tests.

`Loopback`: a real SuperLink + SuperNodes on 127.0.0.1 brought up by deploy/up.sh (TLS + SuperNode
authentication unless told otherwise), on free ports, in a temporary folder; every process it started is stopped
by PID (deploy/down.sh, then a by-PID sweep of the pid files and of the extra processes it launched), even when
the test fails.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from support.processes import descendants

from fltp_flower.flower_processes import QUIET_FLOWER_ENV, run_config_arg

REPO = Path(__file__).resolve().parents[2]
WARM_TASK = re.compile(r"\[warm-clientapp\] pid (\d+): task (\d+) of this process, run (\d+)")
DEPLOY = REPO / "deploy"
BIN = Path(sys.executable).parent


def flower_env(data_home: Path, runs_home: Path) -> dict[str, str]:
    return {**os.environ, **QUIET_FLOWER_ENV, "FLTP_DATA_HOME": str(data_home), "FLTP_RUNS_HOME": str(runs_home),
            "OMP_NUM_THREADS": "1",
            "FLWR_BIN_DIR": str(BIN), "PATH": f"{BIN}:{os.environ.get('PATH', '')}"}


def _kill_group(pid: int, sig: int) -> None:
    try:
        if os.getpgid(pid) == pid:
            os.killpg(pid, sig)
        else:
            os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _is_flower(pid: int) -> bool:
    """The process still runs a Flower program (guards against PIDs reused by someone else's process)."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    return b"flower-super" in cmd or b"flwr" in cmd or b"deploy/" in cmd


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie child of ours counts as gone
        return "State:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False


class Loopback:
    """One loopback deployment in `work`; see deploy/up.sh for the layout."""

    def __init__(self, work: Path, data_home: Path) -> None:
        self.work = work
        self.env = flower_env(data_home, work / "runs")
        self.connection = "fltp-loopback"
        self.seen_pids: set[int] = set()
        self.extra: list[subprocess.Popen] = []

    # ------------------------------------------------------------ bring up / down
    def up(self, node_configs: list[str], mode: str = "auth", wait_s: int = 240) -> str:
        nodes = self.work / "nodes.txt"
        self.work.mkdir(parents=True, exist_ok=True)
        nodes.write_text("\n".join(node_configs) + "\n")
        cmd = [str(DEPLOY / "up.sh"), "-w", str(self.work), "--nodes", str(nodes), "--wait", str(wait_s)]
        cmd += {"auth": [], "tls": ["--no-auth"], "insecure": ["--insecure"]}[mode]
        proc = subprocess.run(cmd, check=False, env=self.env, capture_output=True, text=True, timeout=wait_s + 120)
        self._remember_pids()
        assert proc.returncode == 0, f"up.sh failed:\n{proc.stdout}\n{proc.stderr}\n{self.logs_tail()}"
        return proc.stdout

    def _remember_pids(self) -> None:
        for f in (self.work / "pids").glob("*.pid"):
            try:
                self.seen_pids.add(int(f.read_text().strip()))
            except (OSError, ValueError):
                pass

    def down(self) -> None:
        self._remember_pids()
        for pid in list(self.seen_pids) + [p.pid for p in self.extra]:
            if _is_flower(pid):
                self.seen_pids |= {d for d in descendants(pid) if _is_flower(d)}
        subprocess.run([str(DEPLOY / "down.sh"), "-w", str(self.work), "--timeout", "10"], check=False,
                       env=self.env, capture_output=True, text=True, timeout=120)
        for proc in self.extra:
            if proc.poll() is None:
                _kill_group(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
        for pid in self.seen_pids:  # anything down.sh could not stop (e.g. its pid file was replaced)
            if _alive(pid) and _is_flower(pid):
                _kill_group(pid, signal.SIGKILL)

    def leftover(self) -> list[int]:
        return [p for p in self.seen_pids | {p.pid for p in self.extra} if _alive(p) and _is_flower(p)]

    # ------------------------------------------------------------------ pieces
    @property
    def address(self) -> str:
        return (self.work / "superlink.addr").read_text().strip()

    def pid(self, name: str) -> int:
        return int((self.work / "pids" / f"{name}.pid").read_text().strip())

    def kill(self, name: str) -> None:
        """SIGKILL a SuperNode and its children (a crashed vehicle)."""
        pid = self.pid(name)
        self.seen_pids.add(pid)
        _kill_group(pid, signal.SIGKILL)

    def restart(self, name: str) -> None:
        log = (self.work / "logs" / f"{name}.log").open("ab")
        proc = subprocess.Popen([str(self.work / "launch" / f"{name}.sh")], env=self.env, stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        self.extra.append(proc)

    def start_supernode(self, name: str, node_config: str, key: Path | None) -> subprocess.Popen:
        """A SuperNode outside up.sh's list (e.g. with an unregistered key); stopped by `down`."""
        cmd = [str(DEPLOY / "supernode.sh"), "--home", str(self.work / f"home-{name}"), "--superlink",
               self.address, "--ca", str(self.work / "certs" / "ca.crt"), "--port", str(_free_port()),
               "--node-config", node_config]
        if key is not None:
            cmd += ["--key", str(key)]
        log = (self.work / "logs" / f"{name}.log").open("wb")
        proc = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        self.extra.append(proc)
        return proc

    def cli(self, *args: str, timeout: float = 60, home: Path | None = None) -> subprocess.CompletedProcess:
        env = {**self.env, "FLWR_HOME": str(home or self.work / "home-cli")}
        return subprocess.run([str(BIN / "flwr"), *args], check=False, env=env, capture_output=True, text=True,
                              timeout=timeout)

    def online_nodes(self) -> list[str]:
        proc = self.cli("supernode", "list", self.connection, "--format", "json")
        assert proc.returncode == 0, proc.stdout + proc.stderr
        return [n["node-id"] for n in json.loads(proc.stdout)["nodes"] if n["status"] == "online"]

    def warm_tasks(self, name: str) -> list[tuple[int, int, int]]:
        """(pid, task number in that interpreter, run id) of each task node `name`'s warm ClientApp process ran
        (deploy/warm_clientapp.py logs one line per task into the node's log)."""
        text = (self.work / "logs" / f"{name}.log").read_text()
        return [(int(a), int(b), int(c)) for a, b, c in WARM_TASK.findall(text)]

    def logs_tail(self, chars: int = 1500) -> str:
        parts = []
        for f in sorted((self.work / "logs").glob("*.log")) if (self.work / "logs").exists() else []:
            parts.append(f"--- {f.name}\n{f.read_text(errors='replace')[-chars:]}")
        return "\n".join(parts)

    # ---------------------------------------------------------------- a run
    def run_app(self, run_config: dict[str, object], timeout: float = 900,
                on_line: Callable[[str], None] | None = None) -> tuple[Path, str]:
        """`flwr run <repo> fltp-loopback --stream`; `on_line` sees each output line as it comes. Returns the
        run's output folder and the whole output."""
        runs = self.work / "runs"
        before = set(runs.glob("*")) if runs.exists() else set()
        cfg = {**run_config, "output-dir": str(runs)}
        cmd = [str(BIN / "flwr"), "run", str(REPO), self.connection, "--stream", "--run-config", run_config_arg(cfg)]
        env = {**self.env, "FLWR_HOME": str(self.work / "home-cli")}
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                cwd=self.work, start_new_session=True)
        self.extra.append(proc)
        lines: list[str] = []
        deadline = time.monotonic() + timeout
        try:
            assert proc.stdout is not None
            for line in proc.stdout:
                lines.append(line)
                if on_line is not None:
                    on_line(line)
                if time.monotonic() > deadline:
                    raise TimeoutError(f"flwr run exceeded {timeout} s")
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                _kill_group(proc.pid, signal.SIGKILL)
        text = "".join(lines)
        assert proc.returncode == 0, text[-4000:] + self.logs_tail()
        started = re.search(r"Successfully started run (\d+)", text)
        assert started, text[-4000:]
        # `--stream` can end early on a loaded box (exit 0 mid-run): the SuperLink's run status is the truth
        status = self.wait_finished(started.group(1), deadline - time.monotonic())
        assert status == "finished:completed", f"run {started.group(1)}: {status}\n{text[-3000:]}{self.logs_tail()}"
        new = sorted(set(runs.glob("*")) - before)
        assert len(new) == 1, f"expected one new run folder, got {new}\n{text[-3000:]}"
        return new[0], text


    def run_status(self, run_id: str) -> dict:
        """The SuperLink's record of a run (`flwr ls --run-id … --format json`): status, times, traffic."""
        proc = self.cli("ls", self.connection, "--run-id", run_id, "--format", "json")
        assert proc.returncode == 0, proc.stdout + proc.stderr
        body = json.loads(proc.stdout)
        runs = next(v for v in body.values() if isinstance(v, list))
        return next(r for r in runs if r["run-id"] == run_id)

    def wait_finished(self, run_id: str, seconds: float) -> str:
        deadline = time.monotonic() + max(seconds, 30.0)
        while True:
            status = str(self.run_status(run_id)["status"])
            if status.startswith("finished") or time.monotonic() > deadline:
                return status
            time.sleep(5.0)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def loopback(tmp_path: Path) -> Iterator[Loopback]:
    for tool in ("openssl", "ssh-keygen", "setsid"):
        if subprocess.run(["which", tool], check=False, capture_output=True).returncode != 0:
            pytest.skip(f"{tool} is not installed")
    deployment = Loopback(tmp_path / "lb", tmp_path / "data")
    try:
        yield deployment
    finally:
        deployment.down()
        left = deployment.leftover()
        assert not left, f"processes still running after teardown: {left}"
