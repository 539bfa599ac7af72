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
    "random-bytes": "not an MCAP file",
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
