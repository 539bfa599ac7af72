"""The helpers that start our own Flower processes: the environment, the `flwr run` command, a whole run."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fltp_flower.flower_processes import (
    QUIET_FLOWER_ENV,
    flower_env,
    processes_with_home,
    run_simulation,
    simulation_command,
    stop_processes_with_home,
)


def test_flower_env_is_quiet_isolated_and_on_free_ports(tmp_path: Path) -> None:
    env = flower_env(tmp_path / "home", base={"PATH": "/usr/bin", "KEEP": "1"}, threads=2)
    assert {k: env[k] for k in QUIET_FLOWER_ENV} == QUIET_FLOWER_ENV
    assert env["FLWR_HOME"] == str(tmp_path / "home") and env["OMP_NUM_THREADS"] == "2" and env["KEEP"] == "1"
    assert env["PATH"].split(":") == [str(Path(sys.executable).parent), "/usr/bin"]  # our flwr first
    http, control = int(env["FLWR_LOCAL_SUPERLINK_HTTP_API_PORT"]), int(env["FLWR_LOCAL_CONTROL_API_PORT"])
    assert http != control and min(http, control) > 1024
    bare = flower_env(tmp_path, base={}, own_superlink=False)
    assert "FLWR_LOCAL_SUPERLINK_HTTP_API_PORT" not in bare and bare["PATH"] == str(Path(sys.executable).parent)


def test_simulation_command_is_a_plain_flwr_run() -> None:
    cmd = simulation_command("/app", {"strategy": "fltp-dr", "f1": 0.3}, 10, ray_cpus=3)
    assert cmd[0] == str(Path(sys.executable).parent / "flwr") and cmd[1:4] == ["run", "/app", "--stream"]
    assert cmd[cmd.index("--run-config") + 1] == 'strategy="fltp-dr" f1=0.3'
    assert cmd[cmd.index("--federation-config") + 1] == (
        "num-supernodes=10 client-resources-num-cpus=1 init-args-num-cpus=3")
    assert "init-args" not in simulation_command("/app", {}, 2)[-1]


def test_run_simulation_fails_clearly_without_a_finished_run(tmp_path: Path) -> None:
    env = flower_env(tmp_path / "home", own_superlink=False)
    (tmp_path / "out" / "torn").mkdir(parents=True)  # a run folder without final_model.pt
    with pytest.raises(RuntimeError, match="no new finished run under"):
        run_simulation([sys.executable, "-c", "pass"], env, tmp_path / "out", wait_s=0.5)
    with pytest.raises(subprocess.CalledProcessError):
        run_simulation([sys.executable, "-c", "raise SystemExit(3)"], env, tmp_path / "out", wait_s=0.5)
    (tmp_path / "out" / "old").mkdir()
    (tmp_path / "out" / "old" / "final_model.pt").write_bytes(b"x")
    with pytest.raises(RuntimeError):  # a finished run from before is not this run
        run_simulation([sys.executable, "-c", "pass"], env, tmp_path / "out", wait_s=0.5)
    new = tmp_path / "out" / "zz-new"
    writes = f"import pathlib; p = pathlib.Path({str(new)!r}); p.mkdir(); (p / 'final_model.pt').write_bytes(b'y')"
    assert run_simulation([sys.executable, "-c", writes], env, tmp_path / "out") == new


def _wait_for(test, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not test() and time.monotonic() < deadline:
        time.sleep(0.05)


def test_a_homes_processes_include_children_that_hide_their_environment_and_orphans_are_stopped(tmp_path) -> None:
    """A child without FLWR_HOME in its environment (as a Ray worker whose setproctitle overwrote it) belongs to
    the home of its parent; once orphaned (its parent ended, it ignored SIGTERM) a later stop given what the first
    found still ends it."""
    home = tmp_path / "home"
    child_pid = tmp_path / "child.pid"
    # the parent (FLWR_HOME set) starts a child without it that ignores SIGTERM
    script = f"env -u FLWR_HOME sh -c 'trap \"\" TERM; echo $$ > {child_pid}; exec sleep 300' & wait"
    parent = subprocess.Popen(["sh", "-c", script], env={**os.environ, "FLWR_HOME": str(home)})
    child = -1
    try:
        _wait_for(lambda: child_pid.exists() and child_pid.read_text().strip())
        child = int(child_pid.read_text())
        _wait_for(lambda: child in processes_with_home(home))
        assert b"FLWR_HOME=" not in Path(f"/proc/{child}/environ").read_bytes()
        assert {parent.pid, child} <= set(processes_with_home(home))
        assert processes_with_home(tmp_path / "other") == []
        seen: dict[int, int] = {}
        assert set(stop_processes_with_home(home, timeout_s=0.5, tracked=seen)) >= {parent.pid, child}
        parent.wait(timeout=10)  # the parent ended; the child lives on, orphaned, beyond the home's reach
        assert child not in processes_with_home(home) and Path(f"/proc/{child}").exists()
        stop_processes_with_home(home, timeout_s=0.5, kill=True, tracked=seen)
        _wait_for(lambda: not Path(f"/proc/{child}").exists() or
                  Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z")
        stat = Path(f"/proc/{child}/stat")
        assert not stat.exists() or stat.read_text().rsplit(")", 1)[1].split()[0] == "Z"
    finally:
        for pid in (parent.pid, child):
            try:
                os.kill(pid, 9) if pid > 0 else None
            except ProcessLookupError:
                pass
        parent.wait(timeout=10)
