"""Resuming a job: the code a job's work folder was begun with (`code.sha1`), what an earlier attempt left
there (finished, resumable, nothing, or to be discarded), whether a round log is complete, and the job's lock
(one process at a time per job), and the client replies a finished run lost."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Mapping
from contextlib import ExitStack, contextmanager
from dataclasses import fields
from functools import cache
from pathlib import Path
from typing import Any

from fltp_flower.config import RunConfig
from fltp_flower.data.errors import DataError
from fltp_flower.data.files import file_lock
from fltp_flower.experiments.jobs import REPO, Job, read_finished_log
from fltp_flower.protocol import LOST_REPLY_PREFIXES
from fltp_flower.recording.mcap_log import read_run_log

CODE_FILE = "code.sha1"  # in a job's work folder: the code its run folder was started with


@cache
def code_digest() -> str:
    """sha1 of this checkout's package sources and pyproject.toml: a run is resumed only by the code it began with."""
    digest = hashlib.sha1()
    for path in sorted([*(REPO / "fltp_flower").rglob("*.py"), REPO / "pyproject.toml"]):
        digest.update(path.relative_to(REPO).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def begun_with_this_code(work_dir: Path) -> bool:
    """The job folder's `code.sha1` is this checkout's `code_digest()`."""
    path = work_dir / CODE_FILE
    return path.is_file() and path.read_text().strip() == code_digest()


def full_run_config(job: Job, extra: Mapping[str, Any]) -> dict[str, Any]:
    """The run config the ServerApp sees: the app's defaults (RunConfig) under the job's keys and `extra`."""
    defaults = {f.name.replace("_", "-"): f.default for f in fields(RunConfig)}
    return {**defaults, **job.cell.run_config(job.seed), **extra}


def resumable_run(folder: Path, job: Job, extra: Mapping[str, Any]) -> tuple[str, Path | None, str]:
    """What an earlier attempt left in `folder` (its latest run folder): ("finished", run, why) — a final model and
    a complete round log; ("resume", run, why) — a readable checkpoint the ServerApp will accept (same code, same
    run config by its own rule); ("none", None, why) — nothing there; ("discard", None, why) — anything else."""
    from fltp_flower.serverapp.app import resume_problem
    from fltp_flower.serverapp.run import load_checkpoint

    runs = sorted(p for p in folder.glob("*") if (p / "config.json").is_file()) if folder.is_dir() else []
    if not runs:
        return "none", None, "no earlier attempt"
    last = runs[-1]
    if not begun_with_this_code(folder):
        return "discard", None, f"{last}: begun with other code"
    problem = resume_problem(last, full_run_config(job, {**extra, "resume": str(last)}))
    if problem:
        return "discard", None, f"{last}: {problem}"
    if (last / "final_model.pt").is_file():
        if complete_log(last / "rounds.mcap", job.cell.length):
            return "finished", last, f"{last}: finished"
        return "discard", None, f"{last}: a final model beside an incomplete round log"
    try:
        checkpoint = load_checkpoint(last / "checkpoint.pt")
    except DataError as exc:
        return "discard", None, f"{last}: {exc}"
    return "resume", last, f"{last}: stopped after round {checkpoint['round']}"


def complete_log(log: Path, rounds: int) -> bool:
    """A finished round log (`read_finished_log`) whose selections are rounds 1..`rounds`, each once."""
    topics = read_finished_log(log, rounds) if log.is_file() else None
    return topics is not None and [int(m.get("round", -1)) for m in topics.get("/fl/round/selection", [])] == list(
        range(1, rounds + 1))


def lost_replies(log: Path) -> list[tuple[int, str, int]]:
    """(round, phase, count) of the client replies a round log records as lost: an error reply (a ClientApp that
    raised or a Ray worker killed, e.g. for memory) or no reply before the timeout. An update the server rejected
    (`max-update-norm`, non-finite weights) is not lost: the rule did that on purpose."""
    topics = read_run_log(log)
    lost = []
    for m in topics.get("/fl/round/failures", []):
        n = sum(1 for f in m.get("failures", []) if str(f.get("reason", "")).startswith(LOST_REPLY_PREFIXES))
        if n:
            lost.append((int(m["round"]), str(m["phase"]), n))
    return lost


@contextmanager
def one_process(job: Job, work_dir: Path) -> Iterator[None]:
    """Hold the job's lock (beside `work_dir`, made here) while the block runs; RuntimeError naming the job at once
    when another process holds it."""
    work_dir.mkdir(parents=True, exist_ok=True)
    lock = ExitStack()
    try:
        lock.enter_context(file_lock(work_dir.with_name(work_dir.name + ".lock"), blocking=False))
    except BlockingIOError:
        raise RuntimeError(f"{job.cell.name} seed {job.seed}: another process runs it ({work_dir})") from None
    with lock:
        yield
