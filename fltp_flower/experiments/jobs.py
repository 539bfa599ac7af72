"""A study's jobs: one (cell, seed) each, its command and where its log goes
(`<root>/<study>/<size>/<cell>/seed<k>-<key>.mcap`, or `.csv` for a central cell); whether a log is finished,
the same run's log in another study, and where a job's work folder and kept model go."""

from __future__ import annotations

import os
import re
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fltp_flower.data.errors import DataError
from fltp_flower.data.files import atomic_write
from fltp_flower.experiments.studies import Cell, Study
from fltp_flower.flower_processes import simulation_command
from fltp_flower.recording.mcap_log import read_run_log

REPO = Path(__file__).resolve().parents[2]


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


def copy_atomic(src: Path, dst: Path) -> None:
    """`src`'s bytes to `dst` (folders made), written atomically: `dst` is whole or absent."""
    data = src.read_bytes()
    dst.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(dst, lambda f: f.write(data))


def kept_model_path(keep_models: Path, job: Job, root: Path) -> Path:
    """Where `--keep-models DIR` keeps a job's final global model: its round log's path under DIR instead of
    the study root, `.pt` instead of `.mcap` (DIR/<study>/<size>/<cell>/seed<k>-<key>.pt)."""
    return keep_models / job.log.relative_to(root).with_suffix(".pt")


def quote_arg(arg: str) -> str:
    """`arg` as a shell word (quoted when it holds more than word characters and ./:=-)."""
    return arg if re.fullmatch(r"[\w./:=-]+", arg) else "'" + arg.replace("'", "'\\''") + "'"


def remove_study(study: Study, size: str, root: Path) -> None:
    """Delete a study's logs at `size` (to re-run it from scratch)."""
    shutil.rmtree(root / study.name / size, ignore_errors=True)
