"""A study stopped mid-run (SIGTERM to `fltp experiment run --parallel 2` once its first run has checkpointed round 1)
ends every process of its runs and goes on from that round the next time: the run is resumed, not restarted, and
its log ends like an uninterrupted one."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from fltp_flower.experiments.jobs import is_finished, job_work_dir, jobs
from fltp_flower.experiments.runner import run_study
from fltp_flower.experiments.studies import get_study
from fltp_flower.recording.mcap_log import read_log, read_metadata

pytestmark = pytest.mark.slow
FLTP = Path(sys.executable).parent / "fltp"


def _checkpoint_round(work_dir: Path) -> int:
    """The round of the checkpoint under `work_dir` (-1 while there is none or it is being written)."""
    for path in work_dir.glob("*/checkpoint.pt"):
        try:
            return int(torch.load(path, weights_only=False)["round"])
        except (OSError, EOFError, RuntimeError, KeyError):
            return -1
    return -1


def _descendants(pid: int) -> list[int]:
    """PIDs of every process below `pid` now."""
    parents: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        children = parents.get(todo.pop(), [])
        out += children
        todo += children
    return out


def _describe(pid: int) -> str:
    """A process's command line and whether it has a FLWR_HOME, for a failure message."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:200]
        home = [v for v in Path(f"/proc/{pid}/environ").read_bytes().split(b"\0") if v.startswith(b"FLWR_HOME=")]
    except OSError:
        return "(gone)"
    return f"{cmd} {home}"


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_stopped_study_goes_on_from_the_last_completed_round(flower, tmp_path) -> None:
    study = get_study("smoke")
    root, work = tmp_path / "experiments", tmp_path / "work"
    first = jobs(study, "smoke", None, root)[0]
    first_work = job_work_dir(work, first, root)
    cmd = [str(FLTP), "experiment", "run", "smoke", "--size", "smoke", "--root", str(root), "--work", str(work),
           "--no-report", "--parallel", "2"]  # both federated runs at once, each with its own SuperLink
    proc = subprocess.Popen(cmd, env=flower.env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 600
        while _checkpoint_round(first_work) < 1 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert proc.poll() is None, "the study ended before its first run checkpointed round 1"
        started = _descendants(proc.pid)  # flwr run, SuperLinks, simulation processes of both slots
        proc.send_signal(signal.SIGTERM)  # as `kill PID` or the end of a session would
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(started) >= 4
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and [p for p in started if _alive(p)]:
        time.sleep(0.5)
    left = {p: _describe(p) for p in started if _alive(p)}
    assert not left  # the stop ended every process of both runs
    assert not first.log.exists() and _checkpoint_round(first_work) == 1  # stopped in its second (last) round

    said: list[str] = []
    todo = run_study(study, "smoke", None, root, echo=said.append, flwr_home=flower.flwr_home,
                     runs=flower.runs_home, base_env=flower.env, work=work)
    assert all(is_finished(j.log, j.cell.length) for j in todo)
    assert any("going on from" in line and "stopped after round 1" in line for line in said), said
    assert read_metadata(first.log)["resumed-after-round"] == "1"
    log = read_log(first.log)
    assert [m["round"] for m in log["/fl/round/selection"]] == [1, 2]  # round 1 kept once, round 2 run once
    assert not first_work.exists()  # weights gone once the log is kept

    # an attempt left by other code is not resumed: its folder is deleted and the run starts afresh
    second = todo[1]
    leftover = job_work_dir(work, second, root) / "20000101-000000-fltp-dr-1"
    leftover.mkdir(parents=True)
    (leftover / "config.json").write_text('{"run-config": {}}')
    (leftover.parent / "code.sha1").write_text("not this code\n")
    second.log.unlink()
    said.clear()
    run_study(study, "smoke", None, root, echo=said.append, flwr_home=flower.flwr_home, runs=flower.runs_home,
              base_env=flower.env, work=work)
    assert any("not resumable" in line and "begun with other code" in line for line in said), said
    assert is_finished(second.log, second.cell.length) and "resumed-after-round" not in read_metadata(second.log)


def test_a_stopped_centralized_cell_goes_on_from_its_last_epoch(flower, tmp_path, monkeypatch) -> None:
    """A central cell keeps its checkpoints in its work folder: stopped after epoch 1 of 2 it is resumed there
    (`--resume`: the epoch-1 row kept, epoch 2 trained once); left by other code it starts afresh."""
    from fltp_flower.corpus import ensure_manifest, manifest_path, open_corpus
    from fltp_flower.experiments.jobs import Job
    from fltp_flower.experiments.launch import run_central_job
    from fltp_flower.experiments.resume import CODE_FILE, code_digest
    from fltp_flower.experiments.studies import SMOKE, Cell

    cell = Cell("centralized", {**SMOKE, "kind": "central", "epochs": 2}, 4)
    root, work = tmp_path / "experiments", tmp_path / "work"
    job = Job(cell, 0, root / "smoke" / "smoke" / cell.name / f"seed0-{cell.key(0)}.csv")
    work_dir = job_work_dir(work, job, root)
    monkeypatch.setenv("FLTP_DATA_HOME", flower.env["FLTP_DATA_HOME"])  # the session's tiny city
    corpus = open_corpus(SMOKE["data"])
    ensure_manifest(corpus, 4, SMOKE["alpha"], 0, SMOKE["val-size"])
    out = work_dir / "central"
    proc = subprocess.Popen(job.command(manifest=manifest_path(corpus, 4, SMOKE["alpha"], 0, SMOKE["val-size"]),
                                        out=out), env=flower.env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 600
        while not (out / "last.pt").exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert proc.poll() is None, "train-central ended before its first checkpoint"
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert torch.load(out / "last.pt", weights_only=False)["epoch"] == 0  # stopped in epoch 2 of 2
    first_row = (out / "metrics.csv").read_text().splitlines()[1]
    (work_dir / CODE_FILE).write_text(code_digest() + "\n")
    said: list[str] = []
    run_central_job(job, said.append, flower.env, work_dir)
    assert any(line.startswith("going on from") for line in said), said
    assert any(line.endswith("--resume") for line in said), said
    rows = job.log.read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2"] and rows[1] == first_row
    assert not work_dir.exists()  # checkpoints gone once the log is kept

    # the same folder left by other code: deleted, the cell trained from its first epoch
    out.mkdir(parents=True)
    (out / "last.pt").write_bytes(b"from another version")
    (work_dir / CODE_FILE).write_text("not this code\n")
    job.log.unlink()
    said.clear()
    run_central_job(job, said.append, flower.env, work_dir)
    assert any("not resumable" in line and "starting afresh" in line for line in said), said
    assert not any(line.endswith("--resume") for line in said)
    assert [r.split(",")[0] for r in job.log.read_text().splitlines()[1:]] == ["1", "2"]
