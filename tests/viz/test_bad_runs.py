"""Commands that read a run refuse a file that is not a readable round log: exit 2, one line naming the file
and the problem, and no output written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer
from support.cli import failing_cli

from viz.load import load_run

COMMANDS = {
    "curves": lambda run, out: ["viz", "curves", run, "-o", out],
    "table": lambda run, out: ["viz", "table", run, "--rounds", "1", "-o", out],
    "selection": lambda run, out: ["viz", "selection", run, "-o", out],
    "mcap2rrd": lambda run, out: ["viz", "mcap2rrd", run, "-o", out],
}


def _other_mcap(path: Path) -> None:
    """A valid MCAP file that is not a round log (another program's topic, no /fl/run)."""
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema(name="x", encoding="jsonschema", data=b"{}")
        channel = writer.register_channel(topic="/camera/info", message_encoding="json", schema_id=schema)
        writer.add_message(channel, log_time=1, data=b"{}", publish_time=1)
        writer.finish()


def _bad_file(kind: str, folder: Path, good: Path) -> Path:
    path = folder / f"{kind}.mcap"
    if kind == "missing":
        return path
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        path.write_bytes(good.read_bytes()[:100])
    elif kind == "random-bytes":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "wrong-kind":
        _other_mcap(path)
    return path


KINDS = ("missing", "empty", "truncated", "random-bytes", "wrong-kind")
PROBLEM = {
    "missing": "not a run folder or an existing .mcap file",
    "empty": "empty file",
    "truncated": "cut off before its first complete round-log record",
    "random-bytes": "not an MCAP round log",
    "wrong-kind": "no /fl/run message",
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_bad_run_file_is_one_line_and_no_output(command, kind, runs, tmp_path, monkeypatch, capsys):
    bad = _bad_file(kind, tmp_path, runs[0] / "rounds.mcap")
    out = tmp_path / f"out-{command}.png"
    code, err = failing_cli(COMMANDS[command](str(bad), str(out)), monkeypatch, capsys)
    assert code == 2
    assert len(err) == 1 and str(bad) in err[0] and PROBLEM[kind] in err[0], err
    assert not any(p.name.startswith("out-") for p in tmp_path.iterdir())


def test_a_log_torn_after_complete_rounds_still_reads(runs, tmp_path):
    """A killed run's log (cut inside its tail) keeps its complete rounds: not refused."""
    good = (runs[0] / "rounds.mcap").read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(good[: len(good) - 200])
    data = load_run(torn)
    assert data.config and len(data.eval) >= 1


# ------------------------------------------------------------------ commands that hand a recording to the viewer
VIEWER_COMMANDS = {
    "open": lambda run, out: ["viz", "open", run, "--web"],
    "screenshot": lambda run, out: ["viz", "screenshot", run, "-o", out, "--settle", "0"],
}
RRD_KINDS = (*KINDS, "blueprint-only", "round-log")
RRD_PROBLEM = {
    "missing": "no such .rrd file",
    "empty": "empty file, not a Rerun .rrd recording",
    "truncated": "truncated or corrupt .rrd recording",
    "random-bytes": "not a Rerun .rrd recording (wrong magic bytes)",
    "wrong-kind": "not an fltp-flower recording (application id 'someone-else')",
    "blueprint-only": "no recording in this .rrd (blueprint only)",
    "round-log": "not a Rerun .rrd recording (wrong magic bytes)",
}
_KILLED_RUN = """
import os, sys, rerun as rr
rec = rr.RecordingStream("fltp-flower", recording_id="killed")
rec.save(sys.argv[1])
for r in range(3):
    rec.set_time("round", sequence=r)
    rec.log("/metrics/val/minADE", rr.Scalars(1.0 / (r + 1)))
    rec.flush()
os._exit(0)  # killed: no footer written
"""


@pytest.fixture(scope="module")
def good_rrd(runs: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    from viz.mcap2rrd import mcap_to_rrd

    return mcap_to_rrd(runs[0], tmp_path_factory.mktemp("rrd") / "good.rrd")


def _bad_rrd(kind: str, folder: Path, good: Path, mcap: Path) -> Path:
    import rerun as rr
    import rerun.blueprint as rrb

    path = folder / f"{kind}.rrd"
    if kind == "wrong-kind":  # a valid .rrd of another application
        other = rr.RecordingStream("someone-else", recording_id="x")
        other.save(str(path))
        other.log("/points", rr.Points2D([[0.0, 0.0]]))
        other.flush()
        other.disconnect()
    elif kind == "blueprint-only":
        rrb.Blueprint(rrb.TimeSeriesView(origin="/metrics")).save("fltp-flower", str(path))
    elif kind == "round-log":  # the run's MCAP under an .rrd name
        path.write_bytes(mcap.read_bytes())
    elif kind == "truncated":  # cut inside its last frame, as a run killed mid-write leaves it
        path.write_bytes(good.read_bytes()[:-50])
    else:
        return _bad_file(kind, folder, good).rename(path) if kind != "missing" else path
    return path


@pytest.fixture
def no_viewer(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """Any start of a viewer fails the test; temporary folders go to the returned (empty) folder."""
    import tempfile

    import viz.open
    import viz.screenshot

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("a viewer was started for a bad file")

    monkeypatch.setattr(viz.open.subprocess, "Popen", refuse)
    monkeypatch.setattr(viz.screenshot, "screenshot", refuse)
    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    return temp


@pytest.mark.parametrize("kind", RRD_KINDS)
@pytest.mark.parametrize("command", sorted(VIEWER_COMMANDS))
def test_a_bad_recording_is_one_line_and_no_viewer(command, kind, runs, good_rrd, tmp_path, monkeypatch, capsys,
                                                   no_viewer):
    bad = _bad_rrd(kind, tmp_path, good_rrd, runs[0] / "rounds.mcap")
    out = tmp_path / f"out-{command}.png"
    code, err = failing_cli(VIEWER_COMMANDS[command](str(bad), str(out)), monkeypatch, capsys)
    assert code == 2
    assert len(err) == 1 and str(bad) in err[0] and RRD_PROBLEM[kind] in err[0], err
    assert not out.exists() and not any(no_viewer.iterdir())


@pytest.mark.parametrize("kind", ("truncated", "random-bytes", "wrong-kind"))
@pytest.mark.parametrize("command", sorted(VIEWER_COMMANDS))
def test_a_run_folder_with_a_bad_recording_is_refused(command, kind, runs, good_rrd, tmp_path, monkeypatch, capsys,
                                                      no_viewer):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "rounds.mcap").write_bytes((runs[0] / "rounds.mcap").read_bytes())
    bad = _bad_rrd(kind, tmp_path, good_rrd, runs[0] / "rounds.mcap").rename(folder / "recording.rrd")
    out = tmp_path / f"out-{command}.png"
    code, err = failing_cli(VIEWER_COMMANDS[command](str(folder), str(out)), monkeypatch, capsys)
    assert code == 2 and len(err) == 1 and str(bad) in err[0] and RRD_PROBLEM[kind] in err[0], err
    assert not out.exists()


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("command", sorted(VIEWER_COMMANDS))
def test_a_bad_round_log_to_convert_is_refused_before_any_temp_file(command, kind, runs, tmp_path, monkeypatch,
                                                                    capsys, no_viewer):
    bad = _bad_file(kind, tmp_path, runs[0] / "rounds.mcap")
    out = tmp_path / f"out-{command}.png"
    code, err = failing_cli(VIEWER_COMMANDS[command](str(bad), str(out)), monkeypatch, capsys)
    assert code == 2 and len(err) == 1 and str(bad) in err[0] and PROBLEM[kind] in err[0], err
    assert not out.exists() and not any(no_viewer.iterdir())


@pytest.mark.parametrize("made", ("converted", "killed-run", "run-folder"))
def test_good_recordings_reach_the_viewer(made, runs, good_rrd, tmp_path, monkeypatch, capsys):
    """A whole .rrd, a killed run's (complete frames, no footer) and a run folder's pass the check."""
    import subprocess
    import sys

    import viz.open
    import viz.screenshot

    if made == "converted":
        run = want = good_rrd
    elif made == "killed-run":
        run = want = tmp_path / "killed.rrd"
        subprocess.run([sys.executable, "-c", _KILLED_RUN, str(run)], check=True)
    else:
        run = tmp_path / "run"
        run.mkdir()
        want = run / "recording.rrd"
        want.write_bytes(good_rrd.read_bytes())
    started: list[list[str]] = []

    class Viewer:
        def __init__(self, cmd: list[str]) -> None:
            started.append(cmd)

        def wait(self, timeout: float | None = None) -> int:
            return 0

        def poll(self) -> int:
            return 0

    monkeypatch.setattr(viz.open.subprocess, "Popen", Viewer)
    code, err = failing_cli(["viz", "open", str(run), "--web"], monkeypatch, capsys)
    assert code == 0 and started[0][1] == str(want), err

    def shot(rrd: Path, out: Path, **kwargs: object) -> Path:
        started.append([str(rrd)])
        return Path(out)

    monkeypatch.setattr(viz.screenshot, "screenshot", shot)
    code, err = failing_cli(["viz", "screenshot", str(run), "-o", str(tmp_path / "v.png")], monkeypatch, capsys)
    assert code == 0 and started[-1] == [str(want)], err
