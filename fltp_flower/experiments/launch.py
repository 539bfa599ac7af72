"""One job's run: `flwr run` of a federated cell (resumed after its last completed round when an earlier attempt
left one), or `fltp train-central` of a central cell on the manifest its federated cells use; the log copied to
the job's path, the work folder deleted."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from fltp_flower.data.errors import DataError
from fltp_flower.experiments.jobs import Job, copy_atomic, is_finished, quote_arg
from fltp_flower.experiments.resume import (
    CODE_FILE,
    begun_with_this_code,
    code_digest,
    complete_log,
    lost_replies,
    one_process,
    resumable_run,
)
from fltp_flower.flower_processes import flower_env, stop_processes_with_home

FINAL_OUTPUT_WAIT_S = 300.0  # after `flwr run --stream` returns: the longest wait for the run's last outputs
_ROUND = re.compile(r"\[ROUND (\d+)/(\d+)\]")


def run_job(job: Job, flwr_home: Path, runs: Path, progress: Callable[[str], None], timeout_s: float,
            base_env: Mapping[str, str] | None, keep_model: Path | None, work_dir: Path,
            stop: threading.Event | None = None) -> None:
    """Run one job under `flwr_home` (its local SuperLink's folder `runs`); the job's run folder goes to
    `work_dir`. Copy the round log to `job.log` (and, with `keep_model`, the final global model there), then
    delete `work_dir` (weights). What an earlier attempt left in `work_dir` (`resumable_run`) is resumed after its
    last completed round (same code and config: the result of an uninterrupted run), taken as it is when it
    finished, or deleted. One process at a time per job (a lock beside `work_dir`). RuntimeError naming the job
    when the run fails (its run folder is kept, to be resumed), or when it finished but lost client replies
    (`lost_replies`: its folder is set aside, the job starts afresh next time)."""
    with one_process(job, work_dir):
        _run_job_locked(job, flwr_home, runs, progress, timeout_s, base_env, keep_model, work_dir, stop)


def _run_job_locked(job: Job, flwr_home: Path, runs: Path, progress: Callable[[str], None], timeout_s: float,
                    base_env: Mapping[str, str] | None, keep_model: Path | None, work_dir: Path,
                    stop: threading.Event | None) -> None:
    extra: dict[str, Any] = {"output-dir": str(work_dir)}
    state, earlier, found = resumable_run(work_dir, job, extra)
    if state in ("none", "discard"):
        if state == "discard":
            progress(f"not resumable ({found}): starting afresh")
        for folder in work_dir.glob("*"):
            shutil.rmtree(folder, ignore_errors=True) if folder.is_dir() else folder.unlink()
        (work_dir / CODE_FILE).write_text(code_digest() + "\n")
    else:
        progress(f"going on from {found}")
    if state == "resume":
        extra["resume"] = str(earlier)
    if state != "finished":
        if stop is not None and stop.is_set():
            raise RuntimeError(f"{job.cell.name} seed {job.seed}: not started, the study is stopping")
        _run_flwr(job, flwr_home, runs, progress, timeout_s, base_env, work_dir, extra, stop)
    run_folder = earlier or max((p for p in work_dir.glob("*") if p.is_dir()), default=None)
    log = run_folder / "rounds.mcap" if run_folder else None
    if log is None or not complete_log(log, job.cell.length) or not (run_folder / "final_model.pt").exists():
        raise RuntimeError(f"{job.cell.name} seed {job.seed}: the run did not finish (run folder "
                           f"{run_folder or 'none'}, kept to be resumed)")
    lost = lost_replies(log)
    if lost:  # not the configured experiment: a client's update or selection value is missing from those rounds
        rejected = work_dir.with_name(f"{work_dir.name}.rejected-{time.strftime('%Y%m%d-%H%M%S')}")
        work_dir.rename(rejected)
        raise RuntimeError(
            f"{job.cell.name} seed {job.seed}: the run lost client replies in {len(lost)} rounds (round, phase, "
            f"count: {', '.join(map(str, lost[:5]))}{' ...' if len(lost) > 5 else ''}), e.g. a ClientApp killed "
            f"for memory; not taken as a result. Its folder moved to {rejected}; the next attempt starts afresh")
    copy_atomic(log, job.log)
    if keep_model is not None:
        copy_atomic(run_folder / "final_model.pt", keep_model)
    shutil.rmtree(work_dir, ignore_errors=True)


def _run_flwr(job: Job, flwr_home: Path, runs: Path, progress: Callable[[str], None], timeout_s: float,
              base_env: Mapping[str, str] | None, work_dir: Path, extra: dict[str, Any],
              stop: threading.Event | None = None) -> None:
    """`flwr run` of `job` with `extra` run-config entries; progress from its streamed output; waits for the
    run's final model (`flwr run --stream` may return before the ServerApp has written it). RuntimeError with
    the output's tail when `flwr run` fails."""
    env = {**flower_env(flwr_home, base_env, own_superlink=False), "FLTP_RUNS_HOME": str(runs)}
    started = time.monotonic()
    tail: list[str] = []
    command = job.command(extra=extra)
    progress("running: " + " ".join(quote_arg(a) for a in command))
    proc = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # past `timeout_s`, end the run's processes (its SuperLink among them): the output ends and so does the wait
    watchdog = threading.Timer(timeout_s, stop_processes_with_home, args=(flwr_home,))
    watchdog.daemon = True
    watchdog.start()
    assert proc.stdout is not None
    try:
        for line in proc.stdout:
            tail = (tail + [line.rstrip()])[-30:]
            hit = _ROUND.search(line)
            if hit:
                progress(f"round {hit.group(1)}/{hit.group(2)} ({time.monotonic() - started:.0f} s)")
        proc.wait()
    finally:
        watchdog.cancel()
    if time.monotonic() - started >= timeout_s:
        raise RuntimeError(f"{job.cell.name} seed {job.seed}: stopped after {timeout_s:.0f} s (run folder kept in "
                           f"{work_dir})")
    if proc.returncode != 0:
        raise RuntimeError(f"{job.cell.name} seed {job.seed}: flwr run failed (exit {proc.returncode}; run folder "
                           f"kept in {work_dir}); last output:\n" + "\n".join(tail))
    deadline = time.monotonic() + FINAL_OUTPUT_WAIT_S  # not for ever: a run whose SuperLink ended writes nothing
    while time.monotonic() < deadline and not list(work_dir.glob("*/final_model.pt")) and not (stop and stop.is_set()):
        time.sleep(1.0)
    if not list(work_dir.glob("*/final_model.pt")):
        raise RuntimeError(f"{job.cell.name} seed {job.seed}: no final model in {work_dir}; last output:\n"
                           + "\n".join(tail))


def central_manifest(job: Job) -> Path:
    """The manifest of the federated cells of `job`'s seed (made, with its data, when missing)."""
    from fltp_flower.config import RunConfig
    from fltp_flower.corpus import ensure_manifest, manifest_path, open_corpus

    c = job.cell.config
    rc = RunConfig(mixture=str(c.get("mixture", "")), mixture_size=int(c.get("mixture-size", 0)))
    settings = (job.cell.clients, float(c["alpha"]), job.seed, int(c["val-size"]), rc.mixture_tuple(),
                rc.mixture_scenes())
    corpus = open_corpus(str(c["data"]))
    ensure_manifest(corpus, *settings)
    return manifest_path(corpus, *settings)


def run_central_job(job: Job, progress: Callable[[str], None], base_env: Mapping[str, str] | None,
                    work_dir: Path) -> None:
    """`fltp train-central` on the manifest the federated cells of this seed use; keeps its metrics.csv as the
    job's log. Its checkpoints live in `work_dir` while it runs: a stopped job goes on after its last completed
    epoch (`--resume`) when begun with the same code, else starts afresh. One process at a time per job."""
    with one_process(job, work_dir):
        _run_central_locked(job, progress, base_env, work_dir)


def _run_central_locked(job: Job, progress: Callable[[str], None], base_env: Mapping[str, str] | None,
                        work_dir: Path) -> None:
    from fltp_flower.central import read_checkpoint_file

    manifest = central_manifest(job)
    out = work_dir / "central"
    why = "" if (out / "last.pt").is_file() else "no checkpoint"
    if not why and not begun_with_this_code(work_dir):
        why = "begun with other code"
    if not why:
        try:
            read_checkpoint_file(out / "last.pt")
        except DataError as exc:
            why = str(exc)
    resume = not why
    if resume:
        progress(f"going on from {out / 'last.pt'}")
    else:
        if out.exists():
            progress(f"not resumable ({out}: {why}): starting afresh")
        shutil.rmtree(out, ignore_errors=True)
        (work_dir / CODE_FILE).write_text(code_digest() + "\n")
    cmd = job.command(manifest=manifest, out=out) + (["--resume"] if resume else [])
    progress(" ".join(quote_arg(a) for a in cmd))
    env = {**(os.environ if base_env is None else base_env), "OMP_NUM_THREADS": "2"}
    proc = subprocess.run(cmd, check=False, env=env, capture_output=True, text=True)
    metrics = out / "metrics.csv"
    if proc.returncode != 0 or not is_finished(metrics, job.cell.length):
        raise RuntimeError(f"{job.cell.name} seed {job.seed}: train-central failed (exit {proc.returncode}; its "
                           f"folder kept in {work_dir}, to be resumed):\n" + (proc.stdout + proc.stderr)[-3000:])
    copy_atomic(metrics, job.log)
    shutil.rmtree(work_dir, ignore_errors=True)
    progress(f"{job.cell.length} epochs")
