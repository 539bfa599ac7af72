"""`.venv/bin/fltp viz open|screenshot` find the Rerun viewer their own environment installed when the venv is not
activated (its bin not on PATH): rerun's `spawn` searches PATH for `rerun` unless given `executable_path`."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fltp_flower.flower_processes import free_ports
from viz.screenshot import viewer_problem

REPO = Path(__file__).resolve().parents[2]
FLTP = Path(sys.executable).parent / "fltp"  # the console script of the environment running the tests
STRIPPED_PATH = "/usr/bin:/bin"


def _env(**extra: str) -> dict[str, str]:
    """This environment with PATH stripped of the venv's bin (no `rerun` on it) and this checkout importable."""
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "RERUN_CLI_PATH")}
    env.update(PATH=STRIPPED_PATH, PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]), **extra)
    return env


def test_the_stripped_path_has_no_rerun() -> None:
    assert shutil.which("rerun", path=STRIPPED_PATH) is None  # else the tests below prove nothing


def test_viewer_executable_is_found_without_path_and_runs() -> None:
    code = "from fltp_flower.recording.rerun_log import viewer_executable; print(viewer_executable())"
    out = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, check=True,
                         timeout=120).stdout.strip().splitlines()[-1]
    exe = Path(out)
    assert exe.is_file() and exe.is_relative_to(sys.prefix), (out, sys.prefix)
    version = subprocess.run([str(exe), "--version"], env=_env(), capture_output=True, text=True, timeout=60,
                             check=False)
    assert version.returncode == 0 and "rerun" in version.stdout.lower(), version.stdout + version.stderr


def test_screenshot_spawns_the_viewer_without_path() -> None:
    """The spawn `fltp viz screenshot` makes. The viewer binary runs: it serves (pid printed) or, with no Vulkan
    driver here, panics at once ("No graphics adapter", its own stderr) and the spawn says it did not start; a
    PATH search fails before anything runs: "Failed to find Rerun Viewer executable in PATH"."""
    code = ("from viz.screenshot import ViewerUnavailable, spawn_headless_viewer\n"
            "try:\n"
            "    print('viewer pid', spawn_headless_viewer()._pid, flush=True)\n"
            "except ViewerUnavailable as exc:\n"
            "    print('unavailable:', exc, flush=True)\n")
    proc = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, timeout=120,
                          check=False)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0 and "executable in PATH" not in text, text[-3000:]
    assert "viewer pid " in proc.stdout or "No graphics adapter" in proc.stderr, text[-3000:]
    if "viewer pid " in proc.stdout:
        pid = int(proc.stdout.split("viewer pid ")[1].split()[0])
        try:  # attached to the process that spawned it, which has ended: gone, or ending
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_fltp_viz_open_web_serves_without_the_venv_on_path(runs: list[Path]) -> None:
    web, grpc = free_ports(2)  # two distinct ports
    proc = subprocess.Popen([str(FLTP), "viz", "open", str(runs[0]), "--web", "--web-port", str(web),
                             "--grpc-port", str(grpc)], env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    served = False
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None and not served:
            with socket.socket() as s:
                served = s.connect_ex(("127.0.0.1", web)) == 0
            time.sleep(0.5)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)  # open_run ends its viewer on SIGTERM
        try:
            out = proc.communicate(timeout=20)[0]
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # our own session: fltp and the viewer it started
            out = proc.communicate()[0]
    assert served, out[-3000:]
    assert "web viewer for " in out


@pytest.mark.slow
def test_fltp_viz_screenshot_without_the_venv_on_path(runs: list[Path], tmp_path: Path) -> None:
    problem = viewer_problem()
    if problem:
        pytest.skip(problem)
    png = tmp_path / "viewer.png"
    proc = subprocess.run([str(FLTP), "viz", "screenshot", str(runs[0]), "-o", str(png), "--settle", "4"],
                          env=_env(), capture_output=True, text=True, timeout=180, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert png.stat().st_size > 0
