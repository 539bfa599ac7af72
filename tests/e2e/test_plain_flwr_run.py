"""`flwr run . --stream` as a user types it in the activated venv: Flower's defaults (runtime dependency
installation on, so the SuperLink `uv sync`s the app into a fresh env per run), none of the Makefile's variables
but telemetry and the update check off, a cold uv cache (as on a fresh CI machine), its own Flower home and ports.
The run completes with its round log, its runtime env gets no package (torch and the rest come from this venv),
and the console has no Ray accelerator FutureWarning."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fltp_flower.flower_processes import (
    own_local_superlink_env,
    processes_with_home,
    run_config_arg,
    stop_processes_with_home,
)
from fltp_flower.recording.mcap_log import read_log

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]
CONFIG = {"data": "synthetic:tiny", "val-size": 18, "num-server-rounds": 1, "strategy": "fltp-dr", "f1": 0.5,
          "seed": 2}
NOT_OURS = ("FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION", "RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "UV_CACHE_DIR",
            "FLWR_HOME")


def test_plain_flwr_run_installs_nothing_and_completes(flower, tmp_path: Path) -> None:
    home, runs = tmp_path / "flwr-home", tmp_path / "runs"
    bin_dir = str(Path(sys.executable).parent)  # the venv "activated": its bin first on PATH
    env = {k: v for k, v in os.environ.items() if k not in NOT_OURS}
    env.update(PATH=f"{bin_dir}{os.pathsep}{env.get('PATH', '')}", VIRTUAL_ENV=str(Path(bin_dir).parent),
               FLWR_HOME=str(home), FLWR_TELEMETRY_ENABLED="0", FLWR_DISABLE_UPDATE_CHECK="1",
               UV_CACHE_DIR=str(tmp_path / "uv-cache"), FLTP_DATA_HOME=flower.env["FLTP_DATA_HOME"],
               FLTP_RUNS_HOME=str(runs), **own_local_superlink_env())
    cmd = ["flwr", "run", ".", "--stream", "--run-config", run_config_arg(CONFIG)]
    try:
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600, check=False)
        text = proc.stdout + proc.stderr
        assert proc.returncode == 0, text[-4000:]
        deadline = time.monotonic() + 180  # `--stream` can return before the ServerApp has written its outputs
        while not list(runs.glob("*/final_model.pt")) and time.monotonic() < deadline:
            time.sleep(1.0)
    finally:
        stop_processes_with_home(home, kill=True)
    assert not processes_with_home(home)

    # Flower's runtime dependency installation ran, and installed nothing (simulation/app.py, dependency_installer)
    assert "Installing application dependencies..." in text, text[-4000:]
    took = re.search(r"uv sync took ([\d.]+) seconds", text)
    assert took, text[-4000:]
    installed = [line for line in text.splitlines() if "Installed: [" in line]
    assert not [line for line in installed if re.search(r"\b(torch|nvidia-|triton)", line)], installed
    assert not installed and "No additional application dependencies needed installation." in text, installed
    assert "FutureWarning" not in text and "RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO" not in text, text[-4000:]
    print(f"uv sync took {took.group(1)} s (cold uv cache)")

    (out,) = [p.parent for p in runs.glob("*/final_model.pt")]
    log = read_log(out / "rounds.mcap")
    assert [m["round"] for m in log["/fl/round/eval"]] == [0, 1]
    assert not log["/fl/round/failures"]
    assert "[ROUND 1/1]" in text
