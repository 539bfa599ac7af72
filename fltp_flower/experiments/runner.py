"""Run a study's cells × seeds through `flwr run` (local SuperLink, simulation engine), one at a time.

Each finished run's round log is kept as `<root>/<study>/<size>/<cell>/seed<k>-<key>.mcap` (MCAP only, no
weights; `key` hashes the full run config), written atomically when the run has ended with its last
evaluation. A cell whose log is there is skipped, so a study resumes where it stopped — on this machine or
on a fresh clone with the committed logs. A run in progress keeps its run folder (checkpoint after every round)
in a work folder until its log is kept, so that a study stopped mid-run resumes that run after its last completed
round (`run_job`); the folder, weights and recording included, is then deleted.
"""

from __future__ import annotations

import hashlib
import os
import queue
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import FIRST_EXCEPTION, Future, ThreadPoolExecutor, wait
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, fields
from functools import cache
from pathlib import Path
from typing import Any

from fltp_flower.config import RunConfig
from fltp_flower.data.errors import DataError
from fltp_flower.data.files import atomic_write, file_lock
from fltp_flower.experiments.studies import Cell, Study
from fltp_flower.flower_processes import (
    flower_env,
    free_ports,
    own_local_superlink_env,
    simulation_command,
    stop_processes_with_home,
)
from fltp_flower.recording.mcap_log import read_run_log

REPO = Path(__file__).resolve().parents[2]
FINAL_OUTPUT_WAIT_S = 300.0  # after `flwr run --stream` returns: the longest wait for the run's last outputs
_ROUND = re.compile(r"\[ROUND (\d+)/(\d+)\]")


@dataclass(frozen=True)
class Job:
    """One (cell, seed) of a study and where its log goes."""

    cell: Cell
    seed: int
    log: Path

    def command(self, app: Path = REPO, manifest: Path | None = None, out: Path | None = None,
                extra: dict[str, Any] | None = None) -> list[str]:
        """The plain `flwr run` (or, for a central cell, `fltp train-central`) command of this job; printed,
        so that it can be run by hand. `extra`: run-config entries added for this attempt (output-dir, resume)."""
        if self.cell.central:
            c = self.cell.config
            cmd = [str(Path(sys.executable).parent / "fltp"), "train-central", "--data", str(c["data"]),
                   "--model", str(c["model"]), "--epochs", str(c["epochs"]), "--batch-size", str(c["batch-size"]),
                   "--lr", str(c["lr"]), "--seed", str(self.seed), "--val-size", str(c["val-size"]),
                   "--manifest", str(manifest or "<manifest>"), "--out", str(out or "<out>"), "--threads", "2"]
            return cmd + (["--client", str(c["client"])] if "client" in c else [])
        return simulation_command(app, {**self.cell.run_config(self.seed), **(extra or {})}, self.cell.clients,
                                  ray_cpus(self.cell))


def ray_cpus(cell: Cell, cores: int | None = None) -> int:
    """CPUs the simulation's Ray is told of: this machine's cores, or k1 when more clients train a round, so that
    all k1 train at once (1 thread each, sharing the cores) instead of the last waiting while a core idles. The
    result does not change (seeded clients, FedAvg in client-id order; benchmarks/client_cpus.py checks it)."""
    from fltp_flower.strategies.selectors.base import num_selected

    k1 = num_selected(float(cell.config["f1"]), cell.clients)
    return max(cores or os.cpu_count() or 1, k1)


def jobs(study: Study, size: str, seeds: list[int] | None, root: Path,
         cells: list[str] | None = None) -> list[Job]:
    """Every (cell, seed) of the study at `size`, in run order (seed-major, so a partial study has whole
    seeds of every method); with `cells`, only those cells (names as `fltp experiment list` prints them; an
    unknown name raises ValueError)."""
    chosen = list(seeds) if seeds else list(study.seeds.get(size, (0,)))
    grid = study.cells(size)
    if cells:
        unknown = sorted(set(cells) - {c.name for c in grid})
        if unknown:
            raise ValueError(f"study {study.name!r} ({size}) has no cell {', '.join(unknown)}; "
                             f"its cells: {', '.join(c.name for c in grid)}")
        grid = [c for c in grid if c.name in cells]
    folder = root / study.name / size
    return [Job(cell, s, folder / cell.name / f"seed{s}-{cell.key(s)}.{'csv' if cell.central else 'mcap'}")
            for s in chosen for cell in grid]


def is_finished(log: Path, rounds: int) -> bool:
    """The log is readable and holds the evaluation of round (or epoch) `rounds` (a torn or partial log is
    not). Central cells keep `metrics.csv` (one row per epoch) instead of a round log."""
    if not log.exists():
        return False
    if log.suffix == ".csv":
        try:
            epochs = [int(line.split(",", 1)[0]) for line in log.read_text().splitlines()[1:] if line]
        except (OSError, ValueError):
            return False
        return rounds in epochs
    return read_finished_log(log, rounds) is not None


def read_finished_log(log: Path, rounds: int) -> dict[str, list[dict]] | None:
    """The round log's topics (`read_run_log`) when it is readable, not torn and holds the evaluation of round
    `rounds`; None otherwise (missing, unreadable, torn or partial)."""
    try:
        topics = read_run_log(log)
    except DataError:
        return None
    if topics.get("__torn__"):
        return None
    done = any(int(m.get("round", -1)) == rounds for m in topics.get("/fl/round/eval", []))
    return topics if done else None


def same_run_elsewhere(job: Job, root: Path) -> Path | None:
    """A finished log of exactly this run in another cell or study under `root` (same config hash, file name and
    size folder; its logged run config agrees with the job's on every key the job sets, and it has C clients), so
    that a run shared by several studies — e.g. FLTP at the base config in `fl-vs-local`, `complexity-grid` and
    `beyond` — is trained once. None when there is none."""
    if job.cell.central:
        return None
    size = job.log.parent.parent.name
    wanted = job.cell.run_config(job.seed)
    for other in sorted(root.glob(f"*/{size}/*/{job.log.name}")):
        topics = None if other == job.log else read_finished_log(other, job.cell.length)
        if topics is None:
            continue
        logged = topics["/fl/run"][0].get("config", {})
        clients = [c for m in topics.get("/fl/clients", []) for c in m.get("clients", [])]
        if all(logged.get(k, v) == v for k, v in wanted.items()) and len(clients) == job.cell.clients:
            return other
    return None


def job_work_dir(work: Path, job: Job, root: Path) -> Path:
    """Where a job's run folder (a central job's checkpoints) lives while it runs, and after a stop until resumed:
    `work/<study>/<size>/<cell>/seed<k>-<key>/` (the job's log path under `work`, without the suffix)."""
    return work / job.log.relative_to(root).with_suffix("")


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


def run_job(job: Job, flwr_home: Path, runs: Path, progress: Callable[[str], None], timeout_s: float,
            base_env: Mapping[str, str] | None, keep_model: Path | None, work_dir: Path,
            stop: threading.Event | None = None) -> None:
    """Run one job under `flwr_home` (its local SuperLink's folder `runs`); the job's run folder goes to
    `work_dir`. Copy the round log to `job.log` (and, with `keep_model`, the final global model there), then
    delete `work_dir` (weights). What an earlier attempt left in `work_dir` (`resumable_run`) is resumed after its
    last completed round (same code and config: the result of an uninterrupted run), taken as it is when it
    finished, or deleted. One process at a time per job (a lock beside `work_dir`). RuntimeError naming the job
    when the run fails (its run folder is kept, to be resumed)."""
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
    progress("running: " + " ".join(_quote(a) for a in command))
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


def copy_atomic(src: Path, dst: Path) -> None:
    """`src`'s bytes to `dst` (folders made), written atomically: `dst` is whole or absent."""
    data = src.read_bytes()
    dst.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(dst, lambda f: f.write(data))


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
    progress(" ".join(_quote(a) for a in cmd))
    env = {**(os.environ if base_env is None else base_env), "OMP_NUM_THREADS": "2"}
    proc = subprocess.run(cmd, check=False, env=env, capture_output=True, text=True)
    metrics = out / "metrics.csv"
    if proc.returncode != 0 or not is_finished(metrics, job.cell.length):
        raise RuntimeError(f"{job.cell.name} seed {job.seed}: train-central failed (exit {proc.returncode}; its "
                           f"folder kept in {work_dir}, to be resumed):\n" + (proc.stdout + proc.stderr)[-3000:])
    copy_atomic(metrics, job.log)
    shutil.rmtree(work_dir, ignore_errors=True)
    progress(f"{job.cell.length} epochs")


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
                     + " ".join(_quote(a) for a in job.command()))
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


def kept_model_path(keep_models: Path, job: Job, root: Path) -> Path:
    """Where `--keep-models DIR` keeps a job's final global model: its round log's path under DIR instead of
    the study root, `.pt` instead of `.mcap` (DIR/<study>/<size>/<cell>/seed<k>-<key>.pt)."""
    return keep_models / job.log.relative_to(root).with_suffix(".pt")


def _quote(arg: str) -> str:
    return arg if re.fullmatch(r"[\w./:=-]+", arg) else "'" + arg.replace("'", "'\\''") + "'"


def remove_study(study: Study, size: str, root: Path) -> None:
    """Delete a study's logs at `size` (to re-run it from scratch)."""
    shutil.rmtree(root / study.name / size, ignore_errors=True)
