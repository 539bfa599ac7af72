"""The MCAP round log: schemas, read-back, and recovery of a file torn by a killed process."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from fltp_flower.recording.mcap_log import SCHEMAS, RoundLog, read_log, read_metadata


def _round(log: RoundLog, r: int) -> None:
    log.log("/fl/round/selection", {"round": r, "strategy": "fltp-dr", "selected": [r, r + 1],
                                    "rules": [{"id": r, "rule": "top-complexity"}, {"id": r + 1, "rule": "top-loss"}]})
    log.log("/fl/round/eval", {"round": r, "metrics": {"minADE": 1.0 / r, "minFDE/H": 2.0 / r}})
    log.flush()


def test_round_trip_with_schemas(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with RoundLog(path, metadata={"strategy": "fltp-dr", "seed": 3}) as log:
        log.log("/fl/run", {"config": {"f1": 0.1}, "versions": {"flwr": "1.42"}, "seed": 3})
        for r in (1, 2, 3):
            _round(log, r)
    got = read_log(path)
    assert "__torn__" not in got
    assert [m["round"] for m in got["/fl/round/eval"]] == [1, 2, 3]
    assert got["/fl/round/selection"][1]["rules"][1] == {"id": 3, "rule": "top-loss"}
    assert read_metadata(path) == {"strategy": "fltp-dr", "seed": "3"}
    with path.open("rb") as f:  # a finished file has a summary with every schema as JSON Schema
        summary = make_reader(f, validate_crcs=True).get_summary()
    names = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    assert {SCHEMAS[t][0] for t in SCHEMAS} == set(names)
    assert all(s["type"] == "object" for s in names.values())
    assert all(s.encoding == "jsonschema" for s in summary.schemas.values())


def test_unknown_topic_is_refused(tmp_path: Path) -> None:
    with RoundLog(tmp_path / "x.mcap") as log, pytest.raises(KeyError, match="unknown MCAP topic"):
        log.log("/fl/nope", {})


_KILLED_WRITER = """
import os, signal, sys
from fltp_flower.recording.mcap_log import RoundLog
log = RoundLog(sys.argv[1])
for r in range(1, 6):
    log.log("/fl/round/eval", {"round": r, "metrics": {"minADE": float(r)}})
    log.flush()
log.log("/fl/round/eval", {"round": 6, "metrics": {"minADE": 6.0}})  # not flushed: the round in progress
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_killed_run_keeps_every_flushed_round(tmp_path: Path) -> None:
    path = tmp_path / "torn.mcap"
    proc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(path)], env=os.environ.copy(), check=False)
    assert proc.returncode == -signal.SIGKILL
    got = read_log(path)
    assert got.get("__torn__") == [{}]
    assert [m["round"] for m in got["/fl/round/eval"]] == [1, 2, 3, 4, 5]
