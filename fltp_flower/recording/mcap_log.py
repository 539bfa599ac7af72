"""The MCAP round log of a run (SPEC §7): JSON messages with JSON Schema, one chunk flushed per round.

Topics (schemas in `SCHEMAS`, documented in docs/mcap-schema.md):
  /fl/run               config, versions, seed (once)
  /fl/aggregation       how updates are combined: aggregator, its parameters, DP settings (once)
  /fl/clients           per-client K_c, κ̄_c, city (once, after the complexity protocol)
  /fl/round/candidates  the query pool and every value used by the selector
  /fl/round/selection   the selected ids and the rule that chose each
  /fl/round/train       per-client loss, examples, duration, update norm
  /fl/round/eval        server-side validation metrics, overall and per stratum
  /fl/round/failures    clients that errored, timed out or sent a rejected update
  /fl/round/update-privacy  the DP accountant's cumulative epsilon at delta after the round (DP runs with one)
  /fl/round/report-privacy  with report-epsilon: the ε each client has spent on its noisy reports

`RoundLog.flush()` after every round ends the open chunk and fsyncs, so a killed run keeps every finished round;
`read_log()` reads a finished file and recovers a torn one.
"""

from __future__ import annotations

import json
import os
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from fltp_flower.data.errors import DataError, check_magic

if TYPE_CHECKING:
    from typing import Self

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_IDS = {"type": "array", "items": _INT}


def _obj(props: dict[str, Any], required: list[str] | None = None) -> dict[str, Any]:
    return {"type": "object", "properties": props, "required": required or list(props)}


_CLIENT_VALUE = _obj({"id": _INT, "value": _NUM, "num_examples": _INT}, ["id", "value"])
SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    "/fl/run": ("fltp.Run", _obj({"config": {"type": "object"}, "versions": {"type": "object"}, "seed": _INT})),
    "/fl/aggregation": (
        "fltp.Aggregation",
        _obj({"weighting": {"type": "string"}, "aggregator": {"type": "string"}, "params": {"type": "object"},
              "dp": {"type": "string"}, "clip_norm": _NUM, "noise_multiplier": _NUM, "num_sampled_clients": _INT,
              "noise_stdv": _NUM, "accountant": {"type": "object"},
              "noise_source": {"type": "string"}}, ["weighting", "aggregator", "params", "dp"]),
    ),
    "/fl/round/update-privacy": (
        "fltp.UpdatePrivacy",
        _obj({"round": _INT, "epsilon": _NUM, "delta": _NUM, "releases": _INT}, ["round", "epsilon", "delta"]),
    ),
    "/fl/clients": (
        "fltp.Clients",
        _obj({"clients": {"type": "array", "items": _obj(
            {"id": _INT, "num_examples": _INT, "kappa_mean": _NUM, "city": {"type": "string"}})}}),
    ),
    "/fl/round/candidates": (
        "fltp.Candidates",
        _obj({"round": _INT, "pool": _IDS, "value_name": {"type": "string"},
              "values": {"type": "array", "items": _CLIENT_VALUE}}),
    ),
    "/fl/round/selection": (
        "fltp.Selection",
        _obj({"round": _INT, "strategy": {"type": "string"}, "selected": _IDS,
              "rules": {"type": "array", "items": _obj({"id": _INT, "rule": {"type": "string"}})},
              "inclusion": {"type": "array", "items": _obj({"id": _INT, "pi": _NUM})},
              "inclusion_method": {"type": "string"}},
             ["round", "strategy", "selected", "rules"]),
    ),
    "/fl/round/train": (
        "fltp.Train",
        _obj({"round": _INT, "clients": {"type": "array", "items": _obj(
            {"id": _INT, "loss": _NUM, "num_examples": _INT, "duration_s": _NUM, "update_norm": _NUM},
            ["id", "loss", "num_examples", "duration_s"])}}),
    ),
    "/fl/round/eval": (
        "fltp.Eval",
        _obj({"round": _INT, "metrics": {"type": "object", "additionalProperties": _NUM}}),
    ),
    "/fl/round/timing": (
        "fltp.Timing",
        _obj({"round": _INT, "query_s": _NUM, "select_s": _NUM, "train_s": _NUM, "aggregate_s": _NUM,
              "eval_s": _NUM, "checkpoint_s": _NUM, "log_s": _NUM}, ["round"]),
    ),
    "/fl/round/report-privacy": (
        "fltp.ReportPrivacy",
        _obj({"round": _INT, "norm": {"type": "string"}, "epsilon": _NUM, "loss_clip": _NUM,
              "loss_range": {"type": "array", "items": _NUM}, "kappa_range": {"type": "array", "items": _NUM},
              "loss_reports_now": _IDS, "clients": {"type": "array", "items": _obj(
                  {"id": _INT, "kappa_reports": _INT, "loss_reports": _INT, "epsilon": _NUM})},
              "epsilon_total": _NUM}),
    ),
    "/fl/round/failures": (
        "fltp.Failures",
        _obj({"round": _INT, "phase": {"type": "string"}, "failures": {"type": "array", "items": _obj(
            {"id": _INT, "reason": {"type": "string"}, "claimed_id": _INT}, ["id", "reason"])}}),
    ),
}


class RoundLog:
    """Writer of one run's `.mcap`; use as a context manager or call `close()`."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="fltp-flower")
        self._channels = {
            topic: self._writer.register_channel(
                topic,
                MessageEncoding.JSON,
                self._writer.register_schema(name, SchemaEncoding.JSONSchema, json.dumps(schema).encode()),
            )
            for topic, (name, schema) in SCHEMAS.items()
        }
        if metadata:
            self._writer.add_metadata("run", {k: str(v) for k, v in metadata.items()})
        self._sequence = 0
        self._busy_s = 0.0  # seconds spent writing (log + flush) since the last `busy_since_last()`

    def log(self, topic: str, message: dict[str, Any]) -> None:
        """Append one JSON message on `topic` (a key of SCHEMAS)."""
        if topic not in self._channels:
            raise KeyError(f"unknown MCAP topic {topic!r}; known: {sorted(self._channels)}")
        start = time.perf_counter()
        now = time.time_ns()
        self._sequence += 1
        data = json.dumps(message, separators=(",", ":"), allow_nan=True).encode()
        self._writer.add_message(self._channels[topic], log_time=now, publish_time=now, sequence=self._sequence, data=data)
        self._busy_s += time.perf_counter() - start

    def flush(self) -> None:
        """End the open chunk and sync it to disk (once per round)."""
        start = time.perf_counter()
        self._writer.flush()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._busy_s += time.perf_counter() - start

    def busy_since_last(self) -> float:
        """Seconds this log spent writing and syncing since the previous call."""
        busy, self._busy_s = self._busy_s, 0.0
        return busy

    def close(self) -> None:
        if not self._file.closed:
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def iter_log(path: str | Path) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """(topic, log time in ns, message) of a round log, in write order (CRCs checked). Raises McapError where
    a torn file (killed or still-running run) is cut off, after every complete chunk before it."""
    with Path(path).open("rb") as f:
        for _, channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
            yield channel.topic, message.log_time, json.loads(message.data)


def read_log(path: str | Path) -> dict[str, list[dict[str, Any]]]:
    """All messages of a round log by topic, in write order. A torn file (killed run) yields every complete
    chunk; the result's key "__torn__" is [{}] when the tail was cut off."""
    return _by_topic(path)


def _by_topic(path: str | Path, torn: tuple[type[Exception], ...] = (McapError,)) -> dict[str, list[dict[str, Any]]]:
    """Messages by topic; an exception of `torn` ends the read and marks the result "__torn__"."""
    out: dict[str, list[dict[str, Any]]] = {topic: [] for topic in SCHEMAS}
    try:
        for topic, _, body in iter_log(path):
            out.setdefault(topic, []).append(body)
    except torn:
        out["__torn__"] = [{}]
    return out


MCAP_MAGIC = b"\x89MCAP0\r\n"


def read_run_log(path: str | Path) -> dict[str, list[dict[str, Any]]]:
    """`read_log` for a file that must be a run's round log: DataError naming the file when it is missing,
    empty, not an MCAP file, cut off before its first complete record, unreadable, or not an fltp round log
    (no /fl/run message). A log torn after its first complete chunk (a killed run) is read as `read_log` does."""
    path = check_magic(path, MCAP_MAGIC, "an MCAP round log")
    # torn inside a record raises struct/value errors rather than McapError
    out = _by_topic(path, (McapError, ValueError, struct.error, EOFError, UnicodeDecodeError))
    if not out.get("/fl/run"):
        if out.get("__torn__"):
            raise DataError(path, "truncated or corrupt: cut off before its first complete round-log record")
        raise DataError(path, "not an fltp round log (no /fl/run message)")
    return out


def read_metadata(path: str | Path) -> dict[str, str]:
    """The "run" metadata record (empty when absent or torn before it)."""
    with Path(path).open("rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            for record in reader.iter_metadata():
                if record.name == "run":
                    return dict(record.metadata)
        except (McapError, struct.error, ValueError, EOFError):  # torn before the record
            pass
    return {}


def copy_rounds(source: str | Path, target: RoundLog, upto_round: int) -> int:
    """Re-log into `target` every message of `source` (a finished or torn log) that belongs to the run as a
    whole or to a round <= `upto_round` (what a resumed run keeps). Returns the number of messages copied."""
    copied = 0
    for topic, messages in read_log(source).items():
        if topic not in SCHEMAS:
            continue
        for message in messages:
            if message.get("round", 0) <= upto_round:
                target.log(topic, message)
                copied += 1
    target.flush()
    return copied
