"""viz/: round logs -> tables, curves, selection and partition figures, MCAP -> .rrd, viewer command."""

from __future__ import annotations

import tomllib
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner
from viz_fake_runs import (
    CLIENTS,
    ROUNDS,
    SEEDS,
    STRATEGIES,
    eval_value,
    queried,
    selected_clients,
    timing,
    write_run,
)

from fltp_flower.experiments.results import (
    corpus_table,
    cost_table,
    privacy_section,
    run_corpus,
    run_cost,
    run_privacy,
)
from fltp_flower.recording.mcap_log import RoundLog
from viz.cli import viz_app
from viz.curves import curves_figure, seed_summary
from viz.load import group_labels, load_run, read_rrd, run_paths, run_setting
from viz.selection import selection_figure, selection_frequency
from viz.tables import results_table


def _check_png(path: Path) -> np.ndarray:
    image = mpimg.imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
    assert image[..., :3].std() > 0.02  # not a uniform canvas
    return image


def test_load_run_reads_the_logged_values(runs: list[Path]) -> None:
    run = load_run(runs[0] / "rounds.mcap")
    assert run_paths(runs[0]).mcap == runs[0] / "rounds.mcap" and run.strategy == "fltp-dr" and run.seed == 0
    assert list(run.eval["round"]) == list(range(ROUNDS + 1))
    assert run.eval.loc[3, "minFDE"] == pytest.approx(eval_value("fltp-dr", 0, 3, "minFDE"))
    # round 1 trains clients 2 (25 examples, loss 2+2) and 1 (10 examples, loss 2+1): weighted mean by hand
    loss = run.train_loss().set_index("round")["train_loss"]
    assert loss[1] == pytest.approx((25 * 4.0 + 10 * 3.0) / 35)
    others = [load_run(r) for r in runs]
    assert others[0].group == others[1].group != others[2].group  # seeds share a config, strategies don't
    assert set(group_labels(others).values()) == set(STRATEGIES)


def test_load_run_reads_each_rounds_phases_and_query_count(runs: list[Path]) -> None:
    dr, random = load_run(runs[0]), load_run(runs[2])
    assert (dr.strategy, random.strategy) == ("fltp-dr", "random")
    t = dr.timing.set_index("round")
    assert list(t.index) == list(range(ROUNDS + 1))
    for rnd in range(1, ROUNDS + 1):
        assert t.loc[rnd, "queries"] == len(queried("fltp-dr", rnd))
        assert t.loc[rnd, "query_s"] == pytest.approx(timing("fltp-dr", rnd).get("query_s", np.nan), nan_ok=True)
    assert t["query_s"].isna().sum() == 1 + ROUNDS // 2  # round 0 and the rounds without a query
    assert t.loc[0, "queries"] == 0 and np.isnan(t.loc[0, "query_s"])  # round 0 has no query phase
    assert (random.timing["queries"] == 0).all() and "query_s" not in random.timing


def test_cost_table_sums_rounds_after_the_first_per_seed(runs: list[Path]) -> None:
    loaded = [load_run(r) for r in runs]
    cost = run_cost(loaded[0].timing)
    rounds = range(1, ROUNDS + 1)
    assert cost["rounds"] == ROUNDS
    assert cost["client queries"] == sum(len(queried("fltp-dr", r)) for r in rounds)
    assert cost["query s"] > 0 and cost["query s"] == pytest.approx(sum(timing("fltp-dr", r).get("query_s", 0) for r in rounds))
    assert cost["training s"] == pytest.approx(sum(timing("fltp-dr", r)["train_s"] for r in rounds))
    server = ("select_s", "aggregate_s", "eval_s", "checkpoint_s", "log_s")
    assert cost["server-side s"] == pytest.approx(sum(timing("fltp-dr", r).get(k, 0) for r in rounds for k in server))
    assert cost["all phases s"] == pytest.approx(sum(sum(timing("fltp-dr", r).values()) for r in rounds))
    assert run_cost(loaded[2].timing)["query s"] == 0.0
    table = cost_table([(r.strategy, r.seed, r.timing) for r in reversed(loaded)], ["fltp-dr", "random", "none"])
    table = table.set_index("cell")
    assert list(table.index) == ["fltp-dr", "random"]  # the order asked for; a cell without runs is left out
    assert table.loc["fltp-dr", "seeds"] == " / ".join(str(s) for s in SEEDS)  # seed order, not input order
    assert table.loc["fltp-dr", "client queries"] == " / ".join([f"{cost['client queries']:.0f}"] * len(SEEDS))
    no_timing = loaded[0].timing.iloc[0:0]  # a log written before the timing topic existed
    old = cost_table([("fltp-dr", 0, no_timing), ("fltp-dr", 1, loaded[1].timing)], ["fltp-dr"]).iloc[0]
    assert old["rounds"] == f"n/a / {ROUNDS}" and old["client queries"].startswith("n/a / ")


def test_privacy_table_gives_each_dp_runs_last_epsilon(runs: list[Path], tmp_path: Path) -> None:
    folder = tmp_path / "dp-run"
    folder.mkdir()
    spent = {1: 0.8, 2: 1.3, 3: 1.7}  # cumulative ε per round; written out of order, the last round counts
    with RoundLog(folder / "rounds.mcap", metadata={"strategy": "fltp-dr", "seed": 4}) as log:
        log.log("/fl/run", {"config": {"strategy": "fltp-dr", "seed": 4}, "versions": {}, "seed": 4})
        for rnd in (2, 3, 1):
            log.log("/fl/round/update-privacy", {"round": rnd, "epsilon": spent[rnd], "delta": 1e-5, "releases": rnd})
    dp = load_run(folder)
    assert list(dp.privacy["round"]) == [1, 2, 3] and list(dp.privacy["epsilon"]) == [0.8, 1.3, 1.7]
    assert run_privacy(dp.privacy) == {"accounted rounds": 3.0, "ε": 1.7, "δ": 1e-5}
    plain = load_run(runs[0])  # no DP: no records, no section
    assert plain.privacy.empty and np.isnan(run_privacy(plain.privacy)["ε"])
    assert privacy_section([("fedavg", 0, plain.privacy)], ["fedavg"]) == []
    section = "\n".join(privacy_section([("fedavg", 0, plain.privacy), ("dp", 4, dp.privacy)], ["fedavg", "dp"]))
    assert "| dp | 4 | 3 | 1.70 | 0.000010 |" in section and "| fedavg |" not in section


def test_corpus_table_gives_each_seeds_clients_scenes_and_scene_weighted_kappa(runs: list[Path]) -> None:
    clients = load_run(runs[0]).clients
    corpus = run_corpus(clients)
    assert corpus["clients"] == len(CLIENTS)
    assert corpus["training scenes"] == sum(n for n, _ in CLIENTS.values())
    weighted = sum(n * k for n, k in CLIENTS.values()) / sum(n for n, _ in CLIENTS.values())
    assert corpus["mean κ"] == pytest.approx(weighted)  # weighted by K_c, not the plain mean over clients
    assert weighted != pytest.approx(np.mean([k for _, k in CLIENTS.values()]))
    smaller = clients[clients["id"] != 3]  # seed 0 of the cell below: client 3 missing
    table = corpus_table([("cell", 1, clients), ("other", 0, clients), ("cell", 0, smaller), ("cell", 2, clients.iloc[0:0])],
                         ["cell", "absent", "other"]).set_index("cell")
    assert list(table.index) == ["cell", "other"]
    row = table.loc["cell"]
    assert row["seeds"] == "0 / 1 / 2"  # seed order, not input order
    assert row["clients"] == f"{len(CLIENTS) - 1} / {len(CLIENTS)} / n/a"
    assert row["training scenes"] == f"{sum(n for n, _ in CLIENTS.values()) - CLIENTS[3][0]} / {corpus['training scenes']:.0f} / n/a"
    kappas = [sum(n * k for c, (n, k) in CLIENTS.items() if c != 3) / sum(n for c, (n, _) in CLIENTS.items() if c != 3),
              weighted]
    assert row["mean κ"] == " / ".join([*(f"{k:.3f}" for k in kappas), "n/a"])


def test_a_key_missing_from_an_older_log_groups_as_its_default(tmp_path: Path) -> None:
    older = load_run(write_run(tmp_path / "older", "fltp-dr", 0))  # logged before max-in-flight existed
    newer = load_run(write_run(tmp_path / "newer", "fltp-dr", 1, extra={"max-in-flight": 0}))  # the default
    other = load_run(write_run(tmp_path / "other", "fltp-dr", 2, extra={"max-in-flight": 4}))
    assert "max-in-flight" not in older.config  # the run's own config is left as logged
    assert older.group == newer.group != other.group
    labels = group_labels([older, newer, other])
    assert labels[other.group] == "fltp-dr max-in-flight=4" and labels[older.group] == "fltp-dr max-in-flight=0"
    summary = seed_summary([older, newer, other], ["minADE"])
    assert set(summary.loc[summary["round"] == 1, "n"]) == {2, 1}  # older + newer average as one setting
    assert run_setting({"alpha": 1}) == run_setting({"alpha": 1.0})  # as RunConfig parses them


def test_the_defaults_filled_in_are_the_apps_own() -> None:
    app = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())["tool"]["flwr"]["app"]["config"]
    assert run_setting({}) == {k: v for k, v in app.items() if k not in ("seed", "output-dir")}


def test_curves_show_the_mean_over_seeds_per_strategy(runs: list[Path], tmp_path: Path) -> None:
    fig = curves_figure([load_run(r) for r in runs])
    ax = fig.axes[0]
    assert ax.get_title() == "val minADE"
    lines = {line.get_label().split(" (")[0]: line for line in ax.get_lines()}
    assert set(lines) == set(STRATEGIES)
    for strategy, line in lines.items():
        want = [np.mean([eval_value(strategy, s, r, "minADE") for s in SEEDS]) for r in range(ROUNDS + 1)]
        np.testing.assert_allclose(line.get_ydata(), want)
    assert len(ax.collections) == 2  # one ± std band per strategy
    loss_ax = fig.axes[3]
    assert all(len(line.get_xdata()) == ROUNDS for line in loss_ax.get_lines())  # train loss from round 1
    out = tmp_path / "curves.png"
    result = CliRunner().invoke(viz_app, ["curves", *map(str, runs), "-o", str(out)])
    assert result.exit_code == 0, result.output
    _check_png(out)


def test_curves_draw_constant_velocity_from_the_round_zero_evaluation(tmp_path: Path) -> None:
    """`cv/<metric>` of a run's round-0 evaluation is a dashed line, the mean over runs; none without it."""
    from fltp_flower.recording.mcap_log import RoundLog

    runs = []
    for seed, cv in ((0, 4.0), (1, 5.0)):
        with RoundLog(tmp_path / f"run{seed}" / "rounds.mcap") as log:
            log.log("/fl/run", {"config": {"strategy": "fltp-dr", "seed": seed}, "versions": {}, "seed": seed})
            log.log("/fl/round/eval", {"round": 0, "metrics": {"minADE": 9.0, "minFDE": 18.0, "MR": 1.0,
                                                               "cv/minADE": cv, "cv/minFDE": 2 * cv}})
            log.log("/fl/round/eval", {"round": 1, "metrics": {"minADE": 3.0, "minFDE": 6.0, "MR": 0.5}})
        runs.append(load_run(tmp_path / f"run{seed}"))
    fig = curves_figure(runs, ["minADE", "minFDE", "MR"])
    cv_lines = [[line for line in ax.get_lines() if line.get_label() == "constant velocity"] for ax in fig.axes]
    assert [len(lines) for lines in cv_lines] == [1, 1, 0]  # no cv/MR logged here
    assert list(cv_lines[0][0].get_ydata()) == [4.5, 4.5] and list(cv_lines[1][0].get_ydata()) == [9.0, 9.0]


def test_table_values_equal_the_mcap_values(runs: list[Path], tmp_path: Path) -> None:
    table = results_table([load_run(r) for r in runs], [1, 4], ["minADE", "MR"]).set_index("method")
    for strategy in STRATEGIES:
        for rnd in (1, 4):
            vals = [eval_value(strategy, s, rnd, "MR") for s in SEEDS]
            assert table.loc[strategy, f"MR@{rnd}"] == pytest.approx(np.mean(vals))
            assert table.loc[strategy, f"MR@{rnd} std"] == pytest.approx(np.std(vals, ddof=1))
        assert table.loc[strategy, "seeds"] == 2 and table.loc[strategy, "alpha"] == 0.5
    out = tmp_path / "t.md"
    result = CliRunner().invoke(viz_app, ["table", *map(str, runs), "--rounds", "2", "-o", str(out)])
    assert result.exit_code == 0, result.output
    text = out.read_text()
    mean = np.mean([eval_value("random", s, 2, "minFDE") for s in SEEDS])
    assert "| random | 0.5 | 2 |" in text and f"{mean:.3f} ± 0.071" in text
    csv = pd.read_csv(out.with_suffix(".csv")).set_index("method")
    assert csv.loc["random", "minFDE@2"] == pytest.approx(mean)


def test_a_round_missing_from_a_run_is_left_out(tmp_path: Path) -> None:
    short = load_run(write_run(tmp_path / "short", "fltp-dr", 0, rounds=2))
    table = results_table([short], [2, 4], ["minADE"])
    assert table.loc[0, "minADE@2"] == pytest.approx(eval_value("fltp-dr", 0, 2, "minADE"))
    assert pd.isna(table.loc[0, "minADE@4"])


def test_selection_frequency_matches_the_selections(runs: list[Path], tmp_path: Path) -> None:
    run = load_run(runs[2])  # random, seed 0
    freq = selection_frequency(run).set_index("id")
    for c in CLIENTS:
        times = sum(c in selected_clients("random", 0, r) for r in range(1, ROUNDS + 1))
        assert freq.loc[c, "frequency"] == pytest.approx(times / ROUNDS)
        assert freq.loc[c, "kappa_mean"] == CLIENTS[c][1]
    fig = selection_figure(load_run(runs[0]))
    points = np.concatenate([c.get_offsets() for c in fig.axes[0].collections])
    got = {tuple(p) for p in np.round(points, 6)}
    # fltp-dr: client 2 every round, 1 and 3 on alternate rounds (1 on odd: rounds 1,3,5), 0 never
    assert got == {(0.8, 1.0), (0.5, 0.6), (0.4, 0.4), (0.2, 0.0)}
    out = tmp_path / "sel.png"
    assert CliRunner().invoke(viz_app, ["selection", str(runs[0]), "-o", str(out)]).exit_code == 0
    _check_png(out)


def test_partition_heatmap_counts_strata_per_client(tmp_path: Path) -> None:
    from fltp_flower.data.complexity import METADATA_COLUMNS, NormConstants, write_metadata
    from fltp_flower.data.manifest import DataSource, Manifest, write_manifest

    strata = {"a": "E", "b": "H", "c": "H", "d": "M", "e": "E", "f": "H"}
    meta = pd.DataFrame({c: 0 for c in METADATA_COLUMNS}, index=range(len(strata)))
    meta = meta.assign(
        seq_id=list(strata),
        stratum=list(strata.values()),
        split="train",
        city="A",
        source="x",
        kappa=0.0,
        v=0.0,
        d=0.0,
    )
    work = tmp_path / "work"
    write_metadata(meta, work / "metadata.parquet")
    manifest = Manifest(
        source=DataSource(str(tmp_path), "synthetic"),
        seed=0,
        alpha=0.5,
        num_clients=2,
        clients={0: ["a", "b", "c"], 1: ["d", "e", "f"]},
        client_city={0: "A", 1: "A"},
        validation={"E": [], "M": [], "H": []},
        norm=NormConstants(np.zeros(4), np.ones(4)),
        rank_edges=np.linspace(0, 1, 10),
    )
    write_manifest(manifest, work / "manifests" / "m.json")
    out = tmp_path / "p.png"
    result = CliRunner().invoke(viz_app, ["partition", str(work / "manifests" / "m.json"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    _check_png(out)
    from viz.partition import partition_figure, strata_counts

    counts = strata_counts(manifest, meta)
    assert counts.loc[0].to_dict() == {"E": 1, "M": 0, "H": 2} and counts.loc[1].to_dict() == {
        "E": 1,
        "M": 1,
        "H": 1,
    }
    image = partition_figure(manifest, meta).axes[0].images[0].get_array()
    np.testing.assert_array_equal(image, [[1, 0, 2], [1, 1, 1]])


def test_mcap2rrd_holds_the_round_log_as_time_series(runs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "run.rrd"
    assert CliRunner().invoke(viz_app, ["mcap2rrd", str(runs[1]), "-o", str(out)]).exit_code == 0
    rows = read_rrd(out)
    ade = {r["round"]: r["Scalars:scalars"][0] for r in rows["/metrics/val/minADE"]}
    assert ade == pytest.approx({r: eval_value("fltp-dr", 1, r, "minADE") for r in range(ROUNDS + 1)})
    assert rows["/metrics/val/E/minADE"][0]["Scalars:scalars"][0] == pytest.approx(ade[0] / 2)
    counts = {r["round"]: r["Scalars:scalars"][0] for r in rows["/selection/count/loss"]}
    assert counts == {r: 1.0 for r in range(1, ROUNDS + 1)}
    assert rows["/candidates/loss/3"][0]["Scalars:scalars"][0] == pytest.approx(1.3)


def test_open_uses_the_web_viewer_on_localhost(runs: list[Path], tmp_path: Path) -> None:
    from viz.open import recording_for, viewer_command

    cmd, url = viewer_command(tmp_path / "r.rrd", web=True, web_port=9111, grpc_port=9222)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and "--web-viewer" in cmd
    assert url.startswith("http://127.0.0.1:9111/") and "9222" in url
    native, none = viewer_command(tmp_path / "r.rrd", web=False)
    assert none is None and "--web-viewer" not in native
    converted = recording_for(runs[0])  # no recording.rrd in the folder: converted from the MCAP
    assert "/metrics/val/minADE" in read_rrd(converted)


def test_viz_does_not_import_torch() -> None:
    import subprocess
    import sys

    code = (
        "import sys, viz.cli, viz.load, viz.curves, viz.tables, viz.selection, viz.partition, viz.mcap2rrd, "
        "viz.open, viz.screenshot; sys.exit('torch' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
