"""A PNG of a recording in the real Rerun viewer, headless (native viewer, Mesa lavapipe over Vulkan).

Needs the Vulkan driver (`scripts/install-viewer-deps.sh`); runs with WGPU_BACKEND=vulkan.
"""

from __future__ import annotations

import glob
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from fltp_flower.data.files import atomic_path
from fltp_flower.flower_processes import free_port

if TYPE_CHECKING:
    from rerun.experimental import ViewerClient


class ViewerUnavailable(RuntimeError):
    """The headless viewer cannot run here (no Vulkan driver, no viewer binary, or it failed to start)."""


def viewer_problem() -> str | None:
    """Why the headless viewer cannot run here, or None."""
    if not glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json"):
        return "no Mesa lavapipe Vulkan driver (run scripts/install-viewer-deps.sh)"
    try:
        from rerun.experimental import ViewerClient  # noqa: F401
    except ImportError as exc:
        return f"rerun viewer API unavailable: {exc}"
    from fltp_flower.recording.rerun_log import viewer_executable

    if viewer_executable() is None:
        return "no rerun viewer executable in this environment (rerun-sdk's rerun_cli, or rerun beside python)"
    return None


def spawn_headless_viewer() -> ViewerClient:
    """A headless viewer of this environment (`viewer_executable`, so PATH need not hold the venv's bin), attached
    to this process (ended with it or by `quit`), on a free port. ViewerUnavailable when it does not start."""
    from rerun.experimental import ViewerClient

    from fltp_flower.recording.rerun_log import viewer_executable

    exe = viewer_executable()
    if exe is None:
        raise ViewerUnavailable("no rerun viewer executable in this environment")
    os.environ.setdefault("WGPU_BACKEND", "vulkan")
    os.environ.setdefault("XDG_RUNTIME_DIR", tempfile.mkdtemp(prefix="rerun-xdg-"))
    try:  # executable_path: rerun's spawn otherwise searches PATH for `rerun`
        return ViewerClient.spawn(headless=True, port=free_port(), hide_welcome_screen=True, executable_path=str(exe))
    except Exception as exc:  # adapter / process start failures
        raise ViewerUnavailable(f"the headless viewer did not start: {exc}") from exc


def screenshot(
    rrd: str | Path,
    out: str | Path,
    round: int | None = None,
    settle_s: float = 8.0,
    ready: Callable[[Path], bool] | None = None,
    timeout_s: float = 60.0,
) -> Path:
    """Open `rrd`, move the time cursor to `round` (None: the end) and save a 1920×1080 PNG to `out`.

    Without `ready`, waits `settle_s` for the file to load; with it, retakes the shot every 2 s until
    `ready(png)` or `timeout_s`."""
    problem = viewer_problem()
    if problem:
        raise ViewerUnavailable(problem)
    out = Path(out).resolve()
    client = spawn_headless_viewer()
    with atomic_path(out, suffix=".png") as name:
        tmp = Path(name)

        def written() -> bool:
            return tmp.exists() and tmp.stat().st_size > 0

        with client as viewer:
            viewer.open(str(Path(rrd).resolve()))
            deadline = time.monotonic() + timeout_s
            time.sleep(2.0 if ready else settle_s)
            while True:
                if round is not None:
                    viewer.set_time("round", sequence=int(round))
                    time.sleep(1.0)
                viewer.save_screenshot(str(tmp))
                if ready is None or (written() and ready(tmp)) or time.monotonic() > deadline:
                    break
                time.sleep(2.0)
            viewer.quit()
        if not written():
            raise ViewerUnavailable("the viewer wrote no screenshot")
    return out
