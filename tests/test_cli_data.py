"""`fltp data partition` then `fltp data stats` on the built-in tiny city: the printed table and the heatmap
agree with the manifest they were given."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from fltp_flower.cli import app
from fltp_flower.corpus import metadata, open_corpus
from fltp_flower.data.manifest import read_manifest
from fltp_flower.data.partition import labels_by_id


def test_partition_then_stats_print_and_draw_the_manifest(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "home"))
    runner = CliRunner()
    manifest_path, png = tmp_path / "m.json", tmp_path / "p.png"
    made = runner.invoke(app, ["data", "partition", "synthetic:tiny", "--clients", "3", "--alpha", "0.5",
                               "--val-size", "12", "-o", str(manifest_path)])
    assert made.exit_code == 0, made.output
    manifest = read_manifest(manifest_path)
    sizes = json.loads(made.output.strip().splitlines()[-1])
    assert {int(c): n for c, n in sizes.items()} == {c: len(v) for c, v in manifest.clients.items()}

    shown = runner.invoke(app, ["data", "stats", str(manifest_path), "-o", str(png)])
    assert shown.exit_code == 0, shown.output
    stratum_of = labels_by_id(metadata(open_corpus("synthetic:tiny")))
    rows = {int(line.split()[0]): line.split() for line in shown.output.splitlines() if line.split()[:1] and line.split()[0].isdigit()}
    assert sorted(rows) == [0, 1, 2]
    for cid, ids in manifest.clients.items():
        want = [int((stratum_of.loc[ids] == s).sum()) for s in ("E", "M", "H")]
        assert [int(x) for x in rows[cid][-4:]] == [len(ids), *want]
    assert png.stat().st_size > 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp file left beside it


def test_partition_with_a_mixture_writes_its_own_manifest_not_the_plain_ones(tmp_path: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    from fltp_flower.corpus import manifest_path

    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "home"))
    runner = CliRunner()
    args = ["data", "partition", "synthetic:tiny", "--clients", "2", "--alpha", "0", "--val-size", "12"]
    assert runner.invoke(app, args).exit_code == 0
    made = runner.invoke(app, [*args, "--mixture", "0,0.5,0.5", "--mixture-size", "10"])
    assert made.exit_code == 0, made.output
    corpus = open_corpus("synthetic:tiny")
    plain = read_manifest(manifest_path(corpus, 2, 0.0, 0, 12))
    mixed = read_manifest(manifest_path(corpus, 2, 0.0, 0, 12, (0.0, 0.5, 0.5), 10))
    assert plain.mixture is None and len(mixed.train_ids) == 10 and mixed.mixture_size == 10
    refused = runner.invoke(app, [*args, "--mixture-size", "10"])
    assert refused.exit_code != 0 and "--mixture-size" in refused.output
    too_many = runner.invoke(app, [*args, "--mixture", "0,0.5,0.5", "--mixture-size", "100000"])
    assert too_many.exit_code != 0 and "mixture of 100000 scenes infeasible" in too_many.output
    assert "Traceback" not in too_many.output
    fewer = runner.invoke(app, [*args, "--min-size", "3"])
    assert fewer.exit_code == 0 and read_manifest(manifest_path(corpus, 2, 0.0, 0, 12)).min_size == 2  # own file


def test_a_central_cell_with_a_mixture_trains_on_the_mixtures_manifest(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from fltp_flower.experiments.jobs import Job
    from fltp_flower.experiments.launch import central_manifest
    from fltp_flower.experiments.studies import Cell

    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "home"))
    config = {"kind": "central", "epochs": 1, "data": "synthetic:tiny", "alpha": 0.5, "val-size": 12,
              "mixture": "0,0.5,0.5", "mixture-size": 10}
    manifest = read_manifest(central_manifest(Job(Cell("c", config, 2), 0, tmp_path / "c.csv")))
    assert manifest.mixture == (0.0, 0.5, 0.5) and len(manifest.train_ids) == 10


def test_train_central_then_evaluate_report_the_same_validation_metrics(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "home"))
    runner, out = CliRunner(), tmp_path / "central"
    trained = runner.invoke(app, ["train-central", "--data", "synthetic:tiny", "--epochs", "1", "--batch-size", "16",
                                  "--val-size", "12", "--threads", "1", "--out", str(out)])
    assert trained.exit_code == 0, trained.output
    last = pd.read_csv(out / "metrics.csv").iloc[-1]
    shown = runner.invoke(app, ["evaluate", str(out / "best.pt"), "--data", "synthetic:tiny", "--val-size", "12"])
    assert shown.exit_code == 0, shown.output
    table = {line.split()[0]: line.split()[1:] for line in shown.output.splitlines() if len(line.split()) == 3}
    for name in ("minADE", "minFDE", "minADE/E", "minADE/M", "minADE/H"):
        assert float(table[name][0]) == pytest.approx(last[name], abs=1e-4), name
    assert float(table["AU"][1]) == 1.0  # constant velocity: one mode, certain


def test_train_central_without_a_manifest_validates_on_the_federated_runs_scenes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`fltp train-central` without --manifest scores exactly the scenes (ids and order) that the ServerApp's
    `evaluation_set` scores in a federated run with the same data, seed and val-size, whatever its alpha."""
    import fltp_flower.corpus as corpus_module
    from fltp_flower import central
    from fltp_flower.config import RunConfig
    from fltp_flower.data.partition import validation_set
    from fltp_flower.serverapp import run as server_run

    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "home"))
    seen: dict[str, list[tuple[str, str]]] = {}

    def recorder(name: str):
        def validation_samples(corpus, family, ids, strata):  # the ids a run validates on, not featurized
            seen[name] = list(zip(ids, strata))
            return [], list(strata)
        return validation_samples

    monkeypatch.setattr(corpus_module, "validation_samples", recorder("central"))
    monkeypatch.setattr(corpus_module, "samples", lambda *args, **kwargs: [])
    monkeypatch.setattr(central, "train_central", lambda *args, **kwargs: {"minADE": 0.0})
    trained = CliRunner().invoke(app, ["train-central", "--data", "synthetic:tiny", "--seed", "3",
                                       "--val-size", "12", "--out", str(tmp_path / "central")])
    assert trained.exit_code == 0, trained.output
    for alpha, clients in ((0.5, 3), (0.0, 4)):
        monkeypatch.setattr(server_run, "validation_samples", recorder(f"federated {alpha}"))
        state = server_run.RunState.create(RunConfig(data="synthetic:tiny", seed=3, val_size=12, alpha=alpha),
                                           num_clients=clients)
        server_run.evaluation_set(state)
        assert seen[f"federated {alpha}"] == seen["central"], alpha
    assert len(seen["central"]) == 12 and [s for _, s in seen["central"]] == ["E"] * 4 + ["M"] * 4 + ["H"] * 4
    old = validation_set(metadata(open_corpus("synthetic:tiny")), 12, 3)  # the draw train-central used before
    assert sorted(old["seq_id"]) != sorted(i for i, _ in seen["central"])
