"""Flower's simulation engine on a two-node Ray cluster started with `ray start` (deploy/ray_node.sh) over
loopback: a head and a worker node of 1 CPU each and 2 ClientApp actors of 1 CPU, so one actor must run on the
worker node. The cluster has its own Ray folder and the run its own local SuperLink ports, so nothing else on the
machine joins either; every process is stopped by PID."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
from support.processes import descendants

from fltp_flower.flower_processes import (
    QUIET_FLOWER_ENV,
    free_port,
    own_local_superlink_env,
    run_config_arg,
    stop_processes_with_home,
)
from fltp_flower.recording.mcap_log import read_log

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
RUN = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16, "num-server-rounds": 1, "strategy": "fltp-dr",
       "f1": 1.0, "nu": 1, "record-scenes": 0}



def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _alive_nodes(address: str, env: dict[str, str]) -> int:
    code = (f"import ray; ray.init(address={address!r}, logging_level='ERROR', log_to_driver=False); "
            "print(sum(1 for n in ray.nodes() if n['Alive']))")
    proc = subprocess.run([sys.executable, "-c", code], check=False, env=env, capture_output=True, text=True, timeout=120)
    return int(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0 and proc.stdout.strip() else 0


def _gone(pid: int) -> bool:
    try:
        return "State:\tZ" in Path(f"/proc/{pid}/status").read_text()  # a zombie counts as gone
    except OSError:
        return True


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM the node and every process below it, then SIGKILL what is left after 15 s."""
    pids = {proc.pid} | descendants(proc.pid)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and not all(_gone(p) for p in pids):
            time.sleep(0.2)
        proc.poll()
        if all(_gone(p) for p in pids):
            break


def test_simulation_runs_on_a_two_node_ray_cluster(tmp_path: Path) -> None:
    ray_dir = Path(tempfile.mkdtemp(prefix="fltp-ray-", dir="/tmp"))  # short: Ray's socket paths are limited
    port = free_port()
    address = f"127.0.0.1:{port}"
    home, runs = tmp_path / "flwr-home", tmp_path / "runs"
    env = {**os.environ, **QUIET_FLOWER_ENV, "FLWR_HOME": str(home), "FLTP_DATA_HOME": str(tmp_path / "data"),
           "OMP_NUM_THREADS": "1", "RAY_ADDRESS": address, "RAY_USAGE_STATS_ENABLED": "0",
           **own_local_superlink_env(),
           "PATH": f"{BIN}:{os.environ.get('PATH', '')}", "FLWR_BIN_DIR": str(BIN)}
    node = [str(REPO / "deploy" / "ray_node.sh"), "--num-cpus", "1", "--temp-dir", str(ray_dir)]
    logs = tmp_path / "ray-logs"
    logs.mkdir()
    nodes: list[subprocess.Popen] = []
    try:
        nodes.append(subprocess.Popen([*node, "--head", "--port", str(port)], env=env, start_new_session=True,
                                      stdout=(logs / "head.log").open("w"), stderr=subprocess.STDOUT))
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and _alive_nodes(address, env) < 1:
            assert nodes[0].poll() is None, (logs / "head.log").read_text()[-2000:]
            time.sleep(2)
        nodes.append(subprocess.Popen([*node, "--address", address], env=env, start_new_session=True,
                                      stdout=(logs / "worker.log").open("w"), stderr=subprocess.STDOUT))
        while time.monotonic() < deadline and _alive_nodes(address, env) < 2:
            assert nodes[1].poll() is None, (logs / "worker.log").read_text()[-2000:]
            time.sleep(2)
        assert _alive_nodes(address, env) == 2

        # watch for ClientApp actors below each node while the run goes
        seen: dict[str, set[int]] = {"head": set(), "worker": set()}
        done = threading.Event()

        def watch() -> None:
            while not done.wait(0.5):
                for name, proc in zip(("head", "worker"), nodes, strict=True):
                    seen[name] |= {p for p in descendants(proc.pid) if "ClientAppActor" in _cmdline(p)}

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        try:
            cmd = [str(BIN / "flwr"), "run", str(REPO), "--stream", "--run-config",
                   run_config_arg({**RUN, "output-dir": str(runs)}),
                   "--federation-config", "num-supernodes=2 client-resources-num-cpus=1"]
            proc = subprocess.run(cmd, check=False, env=env, capture_output=True, text=True, timeout=900)
            text = proc.stdout + proc.stderr
            assert proc.returncode == 0, text[-3000:]
            deadline = time.monotonic() + 180  # the run's last outputs can come after the stream ends
            while time.monotonic() < deadline and not list(runs.glob("*/final_model.pt")):
                time.sleep(1)
        finally:
            done.set()
            watcher.join(timeout=10)
        log = read_log(next(runs.glob("*/rounds.mcap")))
        assert sorted(m["round"] for m in log["/fl/round/eval"]) == [0, 1], text[-3000:]
        assert sorted(c["id"] for c in log["/fl/round/train"][0]["clients"]) == [0, 1]
        assert seen["head"] and seen["worker"], (seen, text[-2000:])
    finally:
        stop_processes_with_home(home)
        for proc in reversed(nodes):
            _stop(proc)
        shutil.rmtree(ray_dir, ignore_errors=True)
    for proc in nodes:  # a node killed in `_stop` may take a moment to be reaped on a loaded machine
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass
    assert not [proc.pid for proc in nodes if proc.poll() is None]
