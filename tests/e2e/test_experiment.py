"""`fltp experiment`: a small study end to end — two federated cells of two rounds through `flwr run` and a
one-epoch `fltp train-central` cell on the same manifest — skipped when finished, and its report rebuilt from
the logs alone."""

from __future__ import annotations

import socket

import pandas as pd
import pytest
import torch

from fltp_flower.experiments.jobs import is_finished, jobs, kept_model_path
from fltp_flower.experiments.results import final_results, registered_diffs, write_report
from fltp_flower.experiments.runner import run_study
from fltp_flower.experiments.studies import get_study

pytestmark = pytest.mark.slow
DEFAULT_SUPERLINK_PORT = 39091  # where `flwr run` starts its local SuperLink unless told otherwise


def test_smoke_study_runs_skips_finished_cells_and_rebuilds_its_report(flower, tmp_path) -> None:
    study = get_study("smoke")
    root = tmp_path / "experiments"
    said: list[str] = []
    models = tmp_path / "models"
    todo = run_study(study, "smoke", None, root, echo=said.append, flwr_home=flower.flwr_home,
                     runs=flower.runs_home, base_env=flower.env, keep_models=models)
    assert len(todo) == 3 and all(is_finished(j.log, j.cell.length) for j in todo)
    kept = sorted(models.rglob("*.pt"))  # --keep-models: each federated run's final model, beside no other file
    assert kept == sorted(kept_model_path(models, j, root) for j in todo if not j.cell.central)
    state = torch.load(kept[0], map_location="cpu", weights_only=True)  # a state dict, as final_model.pt
    assert len(state) > 50 and all(torch.is_tensor(v) for v in state.values())
    assert any("flwr run" in line and "strategy=\"fltp-dr\"" in line for line in said)  # the reproducible command
    assert any("round 2/2" in line for line in said)
    assert not list(flower.runs_home.rglob("final_model.pt")) and not list(tmp_path.rglob("final_model.pt"))  # weights are not kept
    report = write_report(study, "smoke", None, root)
    results = pd.read_csv(report.parent / "results.csv")
    assert set(results["cell"]) == {"random", "fltp-dr", "centralized"}
    assert results.groupby("cell")["round"].max().to_dict() == {"random": 2, "fltp-dr": 2, "centralized": 1}
    federated = results[results["cell"] != "centralized"]
    assert federated[["minADE", "cv/minADE", "cv/minFDE"]].notna().all().all()
    assert results["minADE"].notna().all()
    text = report.read_text()
    assert "| fltp-dr |" in text and "| random |" in text and "curves.png" in text
    trained_on = text.split("What each run trained on", 1)[1].split("What each run cost", 1)[0]
    scenes = {line.split(" | ")[0].strip("| "): line.split(" | ")[3] for line in trained_on.splitlines()
              if line.startswith("| ") and not line.startswith("| cell")}
    assert set(scenes) == {"random", "fltp-dr"} and scenes["random"] == scenes["fltp-dr"] and int(scenes["random"]) > 0
    assert (report.parent / "curves.png").stat().st_size > 0
    # the registered test's table (one seed: no interval, so inconclusive) and the pilot's power rule
    assert "The registered test" in text and "| fltp-dr − random | 1 |" in text and "inconclusive" in text
    diffs = registered_diffs(study, final_results(study, "smoke", None, root))
    final = results[results["round"] == 2].set_index("cell")["minFDE"]
    assert diffs == {"fltp-dr − random": [pytest.approx(final["fltp-dr"] - final["random"])]}
    first_csv = (report.parent / "results.csv").read_bytes()

    again: list[str] = []
    run_study(study, "smoke", None, root, echo=again.append, flwr_home=flower.flwr_home, runs=flower.runs_home,
              base_env=flower.env)
    assert again == ["[experiment] smoke (smoke): 3 runs, 3 already done"]  # nothing re-run

    for name in ("results.csv", "results.md", "curves.png"):
        (report.parent / name).unlink()
    write_report(study, "smoke", None, root)  # from the logs alone
    assert (report.parent / "results.csv").read_bytes() == first_csv

    torn = jobs(study, "smoke", None, root)[1].log
    torn.write_bytes(torn.read_bytes()[:120])
    assert not is_finished(torn, 2)  # a torn log is re-run by the next `run`

    # ... by a study with Flower homes of its own, beside another local SuperLink on the default port: its own
    # SuperLinks listen on free ports. With the other logs gone too and two runs at once, the results are the same.
    for job in jobs(study, "smoke", None, root):
        job.log.unlink(missing_ok=True)
    with socket.socket() as other:
        try:
            other.bind(("127.0.0.1", DEFAULT_SUPERLINK_PORT))
            other.listen()
        except OSError:  # already taken (a `make run` or a study on this machine): just as good
            pass
        rerun: list[str] = []
        run_study(study, "smoke", None, root, echo=rerun.append, base_env=flower.env, parallel=2)
    assert rerun[0] == "[experiment] smoke (smoke): 3 runs, 0 already done" and is_finished(torn, 2)
    starts = [i for i, line in enumerate(rerun) if line.startswith("[experiment] run ")]
    ends = [i for i, line in enumerate(rerun) if line.startswith("[experiment] done in")]
    assert len(starts) == len(ends) == 3 and starts[1] < ends[0]  # the second run began before the first ended
    write_report(study, "smoke", None, root)
    assert (report.parent / "results.csv").read_bytes() == first_csv
