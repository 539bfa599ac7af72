"""The helpers that start our own Flower processes: the environment, the `flwr run` command, a whole run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from fltp_flower.flower_processes import QUIET_FLOWER_ENV, flower_env, run_simulation, simulation_command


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
