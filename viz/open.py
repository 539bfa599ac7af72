"""Open a run's `.rrd` in the Rerun viewer: native with a display, else the web viewer bound to 127.0.0.1."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from fltp_flower.recording.mcap_log import read_run_log
from viz.load import RRD_NAME, run_paths


def rerun_binary() -> str:
    """The viewer of this environment (`viewer_executable`: no PATH needed), else `rerun` looked up on PATH."""
    from fltp_flower.recording.rerun_log import viewer_executable

    return str(viewer_executable() or "rerun")


def recording_for(run: str | Path) -> Path:
    """A RUN's recording: the .rrd itself, the folder's recording.rrd, or one converted from its MCAP.

    The file is checked before any viewer starts or anything is written: DataError naming it when the .rrd is
    missing, empty, not an .rrd, truncated or corrupt, or not an fltp recording (`check_recording`), or when
    the round log is not readable (`read_run_log`)."""
    from fltp_flower.recording.rerun_log import check_recording

    path = Path(run).expanduser()
    if path.suffix == ".rrd":
        check_recording(path)
        return path
    if path.is_dir() and (path / RRD_NAME).exists():
        check_recording(path / RRD_NAME)
        return path / RRD_NAME
    from viz.mcap2rrd import mcap_to_rrd

    paths = run_paths(path)
    read_run_log(paths.mcap)  # refused here, before the temporary folder is made
    return mcap_to_rrd(paths.mcap, Path(tempfile.mkdtemp(prefix="fltp-viz-")) / f"{paths.folder.name}.rrd")


def viewer_command(
    rrd: Path, web: bool, web_port: int = 9090, grpc_port: int = 9876
) -> tuple[list[str], str | None]:
    """The viewer command line and, for the web viewer, the URL to open."""
    if not web:
        return [rerun_binary(), str(rrd)], None
    cmd = [
        rerun_binary(),
        str(rrd),
        "--web-viewer",
        "--bind",
        "127.0.0.1",
        "--web-viewer-port",
        str(web_port),
        "--port",
        str(grpc_port),
    ]
    return cmd, f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"


def open_run(run: str | Path, web: bool | None = None, web_port: int = 9090, grpc_port: int = 9876) -> int:
    """Start the viewer in the foreground (Ctrl-C stops it); web when `web`, or when None and no DISPLAY."""
    rrd = recording_for(run)
    use_web = (
        (not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")) if web is None else web
    )
    cmd, url = viewer_command(rrd, use_web, web_port, grpc_port)
    if url:
        print(f"web viewer for {rrd}: open {url}", flush=True)
    proc = subprocess.Popen(cmd)

    def stop(*_: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)  # `kill <pid>` stops the viewer binary too
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        try:
            return proc.wait(timeout=10) or 130
        except subprocess.TimeoutExpired:
            proc.kill()
            return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        if proc.poll() is None:
            proc.kill()
        sys.stdout.flush()
