"""Run a study's cells × seeds through `flwr run` (local SuperLink, simulation engine), one at a time.

Each finished run's round log is kept as `<root>/<study>/<size>/<cell>/seed<k>-<key>.mcap` (MCAP only, no
weights; `key` hashes the full run config), written atomically when the run has ended with its last
evaluation. A cell whose log is there is skipped, so a study resumes where it stopped — on this machine or
on a fresh clone with the committed logs. A run in progress keeps its run folder (checkpoint after every round)
in a work folder until its log is kept, so that a study stopped mid-run resumes that run after its last completed
round (`run_job`); the folder, weights and recording included, is then deleted.

Files: `jobs` (a study's jobs and their logs), `resume` (what an earlier attempt left), `launch` (one job's
`flwr run` or `fltp train-central`); this module runs a study's jobs, one or several at a time (`run_study`).
"""

from __future__ import annotations

import os
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import FIRST_EXCEPTION, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from fltp_flower.experiments.jobs import (
    Job,
    copy_atomic,
    is_finished,
    job_work_dir,
    jobs,
    kept_model_path,
    quote_arg,
    same_run_elsewhere,
)
from fltp_flower.experiments.launch import central_manifest, run_central_job, run_job
from fltp_flower.experiments.studies import Study
from fltp_flower.flower_processes import free_ports, own_local_superlink_env, stop_processes_with_home


@dataclass
class _Slot:
    """Where one of the runs going on at once lives: its Flower home, its SuperLink's runs folder and ports."""

    home: Path
    runs: Path
    ports: dict[str, str] | None = None


def run_study(study: Study, size: str, seeds: list[int] | None, root: Path,
              echo: Callable[[str], None] = print, timeout_s: float = 6 * 3600,
              flwr_home: Path | None = None, runs: Path | None = None,
              base_env: Mapping[str, str] | None = None, keep_models: Path | None = None,
              work: Path | None = None, parallel: int = 1, cells: list[str] | None = None) -> list[Job]:
    """Run the jobs whose logs are missing (or torn); returns every job of the study. Without `flwr_home`
    the study gets a Flower home of its own, and the local SuperLink it starts (on free ports) is stopped at the
    end (by PID); with one (and its SuperLink's `runs` folder) that SuperLink is used and left running. With
    `keep_models`, each federated run's final global model is kept as `kept_model_path(...)` under it. With
    `work`, a federated run keeps its folder under it while it runs (`job_work_dir`), so that a study stopped
    mid-run goes on from the run's last completed round next time (without: a scratch folder, lost at the end).
    `parallel` > 1 runs that many jobs at once, each in a Flower home (and SuperLink) of its own (so not with
    `flwr_home`); results are the same as one at a time. A failure or a stop ends every run in progress (each goes
    on from its last completed round next time) and raises. `cells` runs only those cells (`jobs`)."""
    if parallel < 1 or (parallel > 1 and flwr_home is not None):
        raise ValueError(f"parallel={parallel}: at least 1, and above 1 only with Flower homes of the study's own")
    todo = jobs(study, size, seeds, root, cells)
    left = [j for j in todo if not is_finished(j.log, j.cell.length)]
    echo(f"[experiment] {study.name} ({size}): {len(todo)} runs, {len(todo) - len(left)} already done")
    for job in list(left):
        same = same_run_elsewhere(job, root)
        if same is not None:
            copy_atomic(same, job.log)
            left.remove(job)
            echo(f"[experiment] {job.cell.name} seed {job.seed}: the same run as {same.relative_to(root)}; its log "
                 "reused")
    if not left:
        return todo
    own = flwr_home is None
    scratch = Path(tempfile.mkdtemp(prefix="fltp-exp-")) if own else None
    if scratch:
        slots = [_Slot(scratch / f"flwr-home{f'-{i}' if i else ''}", scratch / f"runs{f'-{i}' if i else ''}")
                 for i in range(parallel)]
    else:
        slots = [_Slot(flwr_home, runs or Path(tempfile.mkdtemp(prefix="fltp-exp-runs-")))]  # type: ignore[arg-type]
    temporary_work = None if work or scratch else Path(tempfile.mkdtemp(prefix="fltp-exp-work-"))
    work = work or temporary_work or scratch / "work"  # type: ignore[operator]
    free: queue.SimpleQueue[_Slot] = queue.SimpleQueue()
    for slot in slots:
        free.put(slot)
    lock, stopping = threading.Lock(), threading.Event()
    durations: list[float] = []
    begun = [0]
    first_error: list[BaseException] = []  # the failure that stopped the study, not the runs it then ended

    def say(msg: str) -> None:
        with lock:
            echo(msg)

    def run_one(job: Job) -> None:
        if stopping.is_set():
            return
        slot = free.get()
        try:
            with lock:
                begun[0] += 1
                mean = sum(durations) / len(durations) if durations else 0.0
                eta = f", ETA {mean * (len(left) - begun[0] + 1) / len(slots) / 60:.0f} min" if durations else ""
                echo(f"[experiment] run {begun[0]}/{len(left)}: {job.cell.name} seed {job.seed}{eta}\n  "
                     + " ".join(quote_arg(a) for a in job.command()))
            started = time.monotonic()
            progress = (lambda msg, j=job: say(f"  {j.cell.name} seed {j.seed}: {msg}"))
            env = base_env if base_env is not None else os.environ
            if job.cell.central:  # FLWR_HOME marks it as the slot's process, so that a stop ends it too
                env = {**env, "FLWR_HOME": str(slot.home)} if own else env
                run_central_job(job, progress, env, job_work_dir(work, job, root))
            else:
                keep = None if keep_models is None else kept_model_path(keep_models, job, root)
                env = base_env if slot.ports is None else {**env, **slot.ports}
                run_job(job, slot.home, slot.runs, progress, timeout_s, env, keep, job_work_dir(work, job, root),
                        stopping)
            with lock:
                durations.append(time.monotonic() - started)
                echo(f"[experiment] done in {durations[-1]:.0f} s -> {job.log}")
        except BaseException as exc:
            with lock:
                first_error.append(exc)
            stopping.set()
            raise
        finally:
            free.put(slot)

    if own:  # each slot's SuperLink on ports of its own (distinct, free now): beside `make run` or another study
        ports = free_ports(2 * len(slots))
        for i, slot in enumerate(slots):
            slot.ports = own_local_superlink_env((ports[2 * i], ports[2 * i + 1]))
    pool = ThreadPoolExecutor(len(slots)) if len(slots) > 1 else None
    futures: list[Future] = []
    try:
        if pool is None:
            for job in left:
                run_one(job)
        else:
            for job in left:  # data and manifests made here, not in a worker thread (their builders fork)
                if job.cell.central:
                    central_manifest(job)
            futures = [pool.submit(run_one, job) for job in left]
            wait(futures, return_when=FIRST_EXCEPTION)
            if first_error:
                raise first_error[0]
    finally:
        stopping.set()
        rounds = 0
        seen: dict[int, int] = {}  # PID -> start time of every process a stop found: stopped again if orphaned
        while True:  # until no worker is left: one may start a process just after a stop, so stop again
            if own:
                for slot in slots:
                    stop_processes_with_home(slot.home, kill=rounds > 0, tracked=seen)
            if not futures or not wait(futures, timeout=2.0)[1]:
                break
            rounds += 1
        if own:  # what outlived the stops (a Ray worker slow to end under load): SIGKILL once it has had 10 s
            for slot in slots:
                stop_processes_with_home(slot.home, kill=True, tracked=seen)
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
        if temporary_work is not None:
            shutil.rmtree(temporary_work, ignore_errors=True)
    return todo
