"""The verdict table that opens docs/results.md: the registered test on the registered seeds only (never the
pilot's), small's paired differences beside it, rebuilt into a marked block of a markdown file."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from fltp_flower.cli import app
from fltp_flower.experiments import verdicts
from fltp_flower.experiments.jobs import REPO, jobs
from fltp_flower.experiments.registered import paired_interval
from fltp_flower.experiments.studies import PILOT_SEEDS, STUDIES
from fltp_flower.recording.mcap_log import RoundLog

FAMILY = (("fltp-dr", "random"), ("fltp-dr", "high-loss"), ("high-loss", "random"))


def _final(fde: dict[str, list[float]], suffix: str = "") -> pd.DataFrame:
    """Final-round rows: cell -> minFDE per seed 1, 2, ..."""
    return pd.DataFrame([{"cell": cell + suffix, "seed": s + 1, "minFDE": v, "minADE": v / 2}
                         for cell, values in fde.items() for s, v in enumerate(values)])


def test_each_claim_gets_the_registered_verdict_and_small_beside_it() -> None:
    rng = np.random.default_rng(0)
    random = 3.0 + rng.normal(0, 0.3, 10)
    dr = random - 0.5 + rng.normal(0, 0.05, 10)  # clearly better than Random
    high = dr + rng.normal(0, 0.02, 10)  # the same as FLTP-DR within 0.1 m
    fleet = _final({"random": list(random), "fltp-dr": list(dr), "high-loss": list(high)})
    small = _final({"random": [4.0, 4.2], "fltp-dr": [3.9, 4.0], "high-loss": [4.1, 4.3]}, "/alpha0.1")
    table = verdicts.verdict_rows(FAMILY, small, fleet).set_index("claim")
    assert list(table.index) == ["FLTP-DR beats Random", "FLTP-DR beats High Loss", "High Loss beats Random"]
    assert table.loc["FLTP-DR beats Random", "verdict"] == "holds"
    assert table.loc["FLTP-DR beats High Loss", "verdict"] == "equivalent within the margin"
    assert table.loc["High Loss beats Random", "verdict"] == "holds"
    mean, lo, hi = paired_interval(dr - random)
    assert table.loc["FLTP-DR beats Random", "fleet ΔminFDE"] == f"{mean:+.3f} [{lo:+.3f}, {hi:+.3f}] * (10 seeds)"
    assert table.loc["FLTP-DR beats Random", "small ΔminFDE (not registered)"].startswith("-0.150 [")
    assert table.loc["FLTP-DR beats Random", "paper ΔminFDE"] == "-0.400 m (-31%)"  # 0.910 − 1.310 in the paper
    # a comparison with no runs at the registered size is "not run", and the others are tested without it
    partial = verdicts.verdict_rows(FAMILY, small, fleet[fleet["cell"] != "high-loss"]).set_index("claim")
    assert partial.loc["High Loss beats Random", "fleet ΔminFDE"] == "not run"
    assert partial.loc["High Loss beats Random", "verdict"].startswith("—")
    assert partial.loc["FLTP-DR beats Random", "verdict"] == "holds"


def _log(path: Path, config: dict, fde: float) -> None:
    with RoundLog(path) as log:
        log.log("/fl/run", {"config": {**config, "output-dir": ""}, "versions": {}, "seed": config["seed"]})
        log.log("/fl/round/eval", {"round": 0, "metrics": {"minADE": 9.0, "minFDE": 18.0}})
        log.log("/fl/round/eval", {"round": 20, "metrics": {"minADE": fde / 2, "minFDE": fde}})


def test_the_pilot_seeds_never_count_at_the_registered_size(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pilot = PILOT_SEEDS[0]
    study = dataclasses.replace(STUDIES["decisive"], seeds={"fleet": (pilot, 1, 2)})
    monkeypatch.setitem(STUDIES, "decisive", study)
    fde = {("random", 1): 3.0, ("random", 2): 3.2, ("fltp-dr", 1): 2.8, ("fltp-dr", 2): 3.1,
           ("high-loss", 1): 3.0, ("high-loss", 2): 3.3}
    for job in jobs(study, "fleet", None, tmp_path):
        job.log.parent.mkdir(parents=True, exist_ok=True)
        # the pilot's FLTP-DR is 10 m better: were it counted, the mean difference would be far below -0.15
        value = fde.get((job.cell.name, job.seed), 3.0 - 10.0 * (job.cell.name == "fltp-dr"))
        _log(job.log, job.cell.run_config(job.seed), value)
    table = verdicts.verdict_table(tmp_path).set_index("claim")
    assert table.loc["FLTP-DR beats Random", "fleet ΔminFDE"] == f"{verdicts.delta_text(np.array([-0.2, -0.1]))} (2 seeds)"
    assert table.loc["FLTP-DR beats Random", "small ΔminFDE (not registered)"] == "no common seed (0 seeds)"


def test_the_small_column_is_the_selection_studys_committed_paired_difference() -> None:
    """From the committed `selection/small` logs, as its results.csv (written by its report) has them."""
    table = verdicts.verdict_table(REPO / "experiments").set_index("claim")
    csv = pd.read_csv(REPO / "experiments/selection/small/results.csv")
    final = csv[csv["round"] == csv.groupby(["cell", "seed"])["round"].transform("max")].set_index(["cell", "seed"])
    for claim, (c, r) in zip(table.index, FAMILY, strict=True):
        a, b = (final.loc[f"{x}/alpha0.1", "minFDE"] for x in (c, r))
        d = (a - b).dropna().to_numpy()
        assert table.loc[claim, "small ΔminFDE (not registered)"] == f"{verdicts.delta_text(d)} ({d.size} seeds)"


def test_write_rebuilds_only_the_marked_block(tmp_path: Path) -> None:
    doc = tmp_path / "results.md"
    doc.write_text(f"# Results\n\nbefore\n{verdicts.BEGIN}\nold table\n{verdicts.END}\n\nafter\n")
    result = CliRunner().invoke(app, ["experiment", "verdicts", "--root", str(REPO / "experiments"),
                                      "--write", str(doc)])
    assert result.exit_code == 0, result.output
    text = doc.read_text()
    assert "old table" not in text and text.startswith("# Results\n\nbefore\n") and text.endswith("\n\nafter\n")
    assert "| FLTP-DR beats Random |" in text and "fltp experiment verdicts --write docs/results.md" in text
    plain = tmp_path / "plain.md"
    plain.write_text("# no block here\n")
    result = CliRunner().invoke(app, ["experiment", "verdicts", "--root", str(REPO / "experiments"),
                                      "--write", str(plain)])
    assert result.exit_code == 2 and f"{plain}: no '{verdicts.BEGIN}'" in result.output
    assert plain.read_text() == "# no block here\n"
