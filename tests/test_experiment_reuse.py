"""The study runner: a run shared by several studies is trained once (its finished log taken from another study when
config hash, size, run config and number of clients all agree; trained otherwise), and Ray is told of enough CPUs
for every selected client to train at once."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from fltp_flower.cli import app
from fltp_flower.experiments.jobs import jobs, ray_cpus, same_run_elsewhere
from fltp_flower.experiments.runner import run_study
from fltp_flower.experiments.studies import STUDIES, Study
from fltp_flower.recording.mcap_log import RoundLog


def _finished_log(path: Path, config: dict, clients: int, rounds: int) -> None:
    with RoundLog(path) as log:
        log.log("/fl/run", {"config": {**config, "output-dir": "", "max-staleness": 0}, "versions": {},
                            "seed": config["seed"]})
        log.log("/fl/clients", {"clients": [{"id": c, "num_examples": 5, "kappa_mean": 1.0, "city": "MIA"}
                                            for c in range(clients)]})
        for r in range(0, rounds + 1, 4):
            log.log("/fl/round/eval", {"round": r, "metrics": {"minADE": 5.0 - 0.1 * r}})


def test_the_plain_fltp_and_fltp_dr_cells_are_one_run_each_across_studies() -> None:
    keys: dict[str, list[str]] = {}
    for study in STUDIES.values():
        if "small" in study.sizes:
            for cell in study.cells("small"):
                if not cell.central:
                    keys.setdefault(cell.key(1), []).append(f"{study.name}/{cell.name}")
    shared = sorted(sorted(v) for v in keys.values() if len(v) > 1)
    # composition's FedAvg cell is FLTP-DR with nu = 1 at the defaults: the same run as these
    assert shared == [["beyond/fltp-dr", "composition/fedavg", "f1/f1-0.3", "nu/nu-1"],
                      ["beyond/random", "complexity-grid/train-mixed", "fl-vs-local/fltp"]]


def test_a_finished_log_of_the_same_run_is_reused_and_a_different_one_is_not(tmp_path: Path) -> None:
    root = tmp_path / "experiments"
    source = jobs(STUDIES["fl-vs-local"], "small", [1], root)[0]  # the FLTP cell
    source.log.parent.mkdir(parents=True)
    _finished_log(source.log, source.cell.run_config(1), source.cell.clients, source.cell.length)
    mini = Study("mini", "", lambda size: [("random", {"strategy": "fltp"})], "random")
    (job,) = jobs(mini, "small", [1], root)
    assert same_run_elsewhere(job, root) == source.log
    said: list[str] = []
    run_study(mini, "small", [1], root, echo=said.append)  # nothing to train: no SuperLink is started
    assert job.log.read_bytes() == source.log.read_bytes()
    assert any("its log reused" in line and "fl-vs-local/small/fltp" in line for line in said)

    other = jobs(Study("mini2", "", lambda size: [("fltp-dr", {"strategy": "fltp-dr"})], "fltp-dr"), "small",
                 [1], root)[0]
    assert same_run_elsewhere(other, root) is None  # another config: another hash
    fake = root / "elsewhere" / "small" / "x" / other.log.name  # same file name, but the log disagrees
    fake.parent.mkdir(parents=True)
    _finished_log(fake, {**other.cell.run_config(1), "strategy": "fltp"}, other.cell.clients, other.cell.length)
    assert same_run_elsewhere(other, root) is None
    fake.unlink()
    _finished_log(fake, other.cell.run_config(1), other.cell.clients - 1, other.cell.length)  # other C
    assert same_run_elsewhere(other, root) is None
    _finished_log(fake, other.cell.run_config(1), other.cell.clients, other.cell.length - 4)  # not finished
    assert same_run_elsewhere(other, root) is None


def test_ray_is_told_of_enough_cpus_for_all_selected_clients_to_train_at_once(tmp_path: Path) -> None:
    (job,) = [j for j in jobs(STUDIES["selection"], "small", [1], tmp_path) if j.cell.name == "random/alpha0.1"]
    assert ray_cpus(job.cell, cores=2) == 3  # k1 = 3 of C = 10 on 2 cores
    assert ray_cpus(job.cell, cores=16) == 16
    federation = job.command()[job.command().index("--federation-config") + 1]
    assert federation == f"num-supernodes=10 client-resources-num-cpus=1 init-args-num-cpus={ray_cpus(job.cell)}"


def test_cells_runs_only_the_named_cells_and_an_unknown_name_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "experiments"
    source = jobs(STUDIES["fl-vs-local"], "small", [1, 2], root)[0]  # FLTP, seed 1: reused below
    source.log.parent.mkdir(parents=True)
    _finished_log(source.log, source.cell.run_config(1), source.cell.clients, source.cell.length)
    mini = Study("mini", "", lambda size: [("random", {"strategy": "fltp"}), ("dr", {"strategy": "fltp-dr"})],
                 "random")
    assert [(j.cell.name, j.seed) for j in jobs(mini, "small", [1, 2], root, ["dr"])] == [("dr", 1), ("dr", 2)]
    said: list[str] = []

    def echo(line: str) -> None:  # the first line counts the runs: stop before any training if "dr" is among them
        said.append(line)
        assert said[0] == "[experiment] mini (small): 1 runs, 0 already done"

    done = run_study(mini, "small", [1], root, echo=echo, cells=["random"])
    assert [j.cell.name for j in done] == ["random"] and done[0].log.exists()
    assert not (root / "mini" / "small" / "dr").exists()
    with pytest.raises(ValueError, match="no cell nope.*its cells: random, dr"):
        jobs(mini, "small", [1], root, ["dr", "nope"])

    result = CliRunner().invoke(app, ["experiment", "run", "nu", "--cells", "nu-1,nu-9", "--root", str(root)])
    assert result.exit_code == 2 and "no cell nu-9" in result.output and not (root / "nu").exists()
