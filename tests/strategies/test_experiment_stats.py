"""The experiment runner's pure parts: study grids, config keys, paired statistics, the summary table."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from fltp_flower.experiments.jobs import is_finished, jobs
from fltp_flower.experiments.paper import PaperRow, paper_rows
from fltp_flower.experiments.results import (
    _central_cv,
    contender_table,
    delta_text,
    final_rows,
    first_round_beating_cv,
    pair_table,
    paired_interval,
    paper_table,
    round_table,
    stratum_table,
    summary_table,
)
from fltp_flower.experiments.studies import SIZES, STUDIES, Cell, get_study


def test_every_study_builds_its_cells_at_every_size_with_distinct_names() -> None:
    for study in STUDIES.values():
        for size in study.sizes:
            cells = study.cells(size)
            names = [c.name for c in cells]
            assert len(names) == len(set(names)) >= 2, study.name
            assert study.reference in {n.split("/")[0] for n in names}, study.name
            for c in cells:
                assert (c.central or c.config["strategy"]) and c.length >= 1 and c.clients >= 2
    assert set(SIZES) == {"small", "paper"}
    paper = {c.name: c for c in get_study("selection").cells("paper")}
    assert paper["fltp-dr/alpha0.1"].clients == 100 and paper["fltp-dr/alpha0.1"].config["nu"] == 15


def test_cell_key_changes_with_any_setting_and_the_seed() -> None:
    cell = Cell("a", {"strategy": "fltp", "lr": 0.003}, 10)
    assert cell.key(0) == Cell("b", {"lr": 0.003, "strategy": "fltp"}, 10).key(0)  # order-free, name-free
    assert len({cell.key(0), cell.key(1), Cell("a", {"strategy": "fltp", "lr": 0.001}, 10).key(0),
                Cell("a", {"strategy": "fltp", "lr": 0.003}, 12).key(0)}) == 4


def test_mixture_fixed_is_mixture_at_one_corpus_size() -> None:
    plain, fixed = get_study("mixture"), get_study("mixture-fixed")
    assert fixed.sizes == ("small",) and fixed.pairs == plain.pairs and fixed.reference == plain.reference
    for a, b in zip(plain.cells("small"), fixed.cells("small"), strict=True):
        assert b.name == a.name and b.config == {**a.config, "mixture-size": 480} and b.clients == a.clients
        assert b.key(1) != a.key(1)


def test_reference_is_the_same_group_when_it_exists() -> None:
    sel = get_study("selection")
    names = [c.name for c in sel.cells("small")]
    assert sel.reference_of("fltp-dr/alpha1", names) == "random/alpha1"
    unc = get_study("uncertainty")
    assert unc.reference_of("fltp-nll/f2-0.3", [c.name for c in unc.cells("small")]) == "fltp"


def test_paired_interval_is_the_paired_t_interval() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 0.2, 5), rng.normal(1.1, 0.2, 5)
    mean, lo, hi = paired_interval(a - b)
    ref = stats.ttest_rel(a, b).confidence_interval(0.95)
    assert (lo, hi) == pytest.approx((ref.low, ref.high)) and mean == pytest.approx(np.mean(a - b))
    one = paired_interval(np.array([0.3]))
    assert one[0] == 0.3 and np.isnan(one[1]) and np.isnan(one[2])


def test_summary_table_pairs_by_seed_and_marks_distinguishable_differences() -> None:
    rows = []
    for seed in range(4):
        for cell, shift in (("random", 0.0), ("better", -0.5), ("same", 0.0)):
            noise = 0.01 * ((seed * 7 + len(cell)) % 5 - 2)
            for rnd, extra in ((1, 1.0), (2, 0.0)):
                rows.append({"cell": cell, "seed": seed, "round": rnd, "minADE": 2.0 + seed + shift + noise + extra,
                             "minFDE": 4.0 + seed + shift + noise + extra, "MR": 0.5,
                             "cv/minADE": 3.0, "cv/minFDE": 10.0})
    final = final_rows(pd.DataFrame(rows))
    assert set(final["round"]) == {2}
    table = summary_table(final, lambda c: "random", ["random", "better", "same"]).set_index("cell")
    assert table.loc["better", "ΔminADE"].endswith("*") and table.loc["better", "ΔminADE"].startswith("-0.5")
    assert not table.loc["same", "ΔminADE"].endswith("*")
    ref = final[final["cell"] == "random"]
    beats = int(((ref["minADE"] < ref["cv/minADE"]) & (ref["minFDE"] < ref["cv/minFDE"])).sum())
    assert 0 < beats < 4 and table.loc["random", "beats CV"] == f"{beats}/4"
    assert "ΔminADE" not in table.columns or pd.isna(table.loc["random", "ΔminADE"])


def _per_round_results() -> pd.DataFrame:
    """Two cells × 3 seeds × rounds 0-3: "faster" is 1.5 m ahead of "fltp" at round 2 only (and level at 1 and 3);
    CV is 5 m / 10 m, beaten first at round 2 by "faster" and at round 3 by "fltp" (never by "fltp" on seed 2, and
    on seed 1 its round-3 model beats CV on minADE only)."""
    rows = []
    for seed in range(3):
        for cell in ("fltp", "faster"):
            for rnd, ade in ((0, 12.0), (1, 8.0), (2, 6.0), (3, 4.0)):
                ade = ade + 0.1 * seed + 0.01 * (seed * seed % 3)
                if cell == "faster" and rnd == 2:
                    ade -= 1.5
                if cell == "fltp" and seed == 2 and rnd == 3:
                    ade = 5.5
                fde = 11.0 if (cell, seed, rnd) == ("fltp", 1, 3) else 2 * ade
                rows.append({"cell": cell, "seed": seed, "round": rnd, "minADE": ade, "minFDE": fde,
                             "MR": 0.5, "cv/minADE": 5.0, "cv/minFDE": 10.0})
    return pd.DataFrame(rows)


def test_round_table_pairs_the_cells_at_every_evaluated_round() -> None:
    table = round_table(_per_round_results(), lambda c: "fltp", ["fltp", "faster"])
    assert list(zip(table["round"], table["cell"])) == [(r, c) for r in (1, 2, 3) for c in ("fltp", "faster")]
    faster = table[table["cell"] == "faster"].set_index("round")
    assert faster.loc[2, "ΔminADE"].startswith("-1.500") and faster.loc[2, "ΔminADE"].endswith("*")
    assert not faster.loc[1, "ΔminADE"].endswith("*")
    assert table[table["cell"] == "fltp"]["ΔminADE"].isna().all()  # the reference has no difference to itself


def test_first_round_beating_cv_is_per_seed_and_says_never() -> None:
    results = _per_round_results()
    table = first_round_beating_cv(results, ["fltp", "faster", "absent"]).set_index("cell")
    assert list(table.index) == ["fltp", "faster"]
    assert table.loc["faster", "first round beating CV"] == "2 / 2 / 2"
    assert table.loc["fltp", "first round beating CV"] == "3 / never / never"
    no_cv = first_round_beating_cv(results.assign(**{"cv/minADE": float("nan")}), ["fltp"])
    assert no_cv.iloc[0]["first round beating CV"] == "n/a / n/a / n/a"


def test_contender_is_paired_with_every_other_method_of_its_group_only() -> None:
    rows = []
    for seed in range(3):
        for group, gap in (("a0.1", -0.4), ("a1", 0.0)):
            for method, shift in (("random", 0.0), ("loss", gap / 2), ("dr", gap)):
                noise = 0.01 * ((seed * 5 + len(method)) % 3 - 1)
                rows.append({"cell": f"{method}/{group}", "seed": seed, "round": 4, "minADE": 2.0 + seed + shift + noise,
                             "minFDE": 4.0 + seed + 2 * shift + noise})
    rows = [r for r in rows if not (r["cell"] == "loss/a1" and r["seed"] == 2)]  # one run missing
    order = [f"{m}/{g}" for g in ("a0.1", "a1") for m in ("random", "loss", "dr")]
    table = contender_table(pd.DataFrame(rows), "dr", order)
    assert list(zip(table["cell"], table["against"])) == [
        ("dr/a0.1", "random/a0.1"), ("dr/a0.1", "loss/a0.1"), ("dr/a1", "random/a1"), ("dr/a1", "loss/a1")]
    got = table.set_index("against")
    assert got.loc["random/a0.1", "ΔminADE"].startswith("-0.4") and got.loc["random/a0.1", "ΔminADE"].endswith("*")
    assert got.loc["loss/a0.1", "ΔminFDE"].startswith("-0.4") and got.loc["loss/a0.1", "ΔminFDE"].endswith("*")
    assert not got.loc["random/a1", "ΔminADE"].endswith("*") and got.loc["loss/a1", "seeds"] == 2
    assert contender_table(pd.DataFrame(rows), "nobody", order).empty
    assert delta_text(np.array([])) == "no common seed"


def test_a_studys_own_pairs_name_its_cells_and_are_paired_over_common_seeds() -> None:
    for study in STUDIES.values():
        names = {c.name for size in study.sizes for c in study.cells(size)}
        assert {n for pair in study.pairs for n in pair} <= names, study.name
    assert ("fltp-dr-prob-hajek", "fltp-dr-prob") in get_study("beyond").pairs
    rows = [{"cell": c, "seed": s, "round": 4, "minADE": v + s, "minFDE": 2 * v + s}
            for s in (1, 2, 3) for c, v in (("hajek", 2.0 + 0.01 * s * s), ("prob", 2.5))
            if not (c == "hajek" and s == 3)]  # seed 3 of one side missing: paired over seeds 1 and 2
    table = pair_table(pd.DataFrame(rows), [("hajek", "prob"), ("prob", "absent")])
    assert list(zip(table["cell"], table["against"], table["seeds"])) == [("hajek", "prob", 2)]
    mean, lo, hi = paired_interval(np.array([-0.49, -0.46]))
    assert table["ΔminADE"][0] == f"{mean:+.3f} [{lo:+.3f}, {hi:+.3f}] *"  # the interval excludes 0
    assert table["ΔminFDE"][0].startswith("-0.950 [")


def test_paper_rows_cover_every_cell_of_the_studies_the_paper_reports() -> None:
    for name in ("selection", "fl-vs-local", "uncertainty", "mixture", "mixture-fixed", "f1", "nu"):
        for size in get_study(name).sizes:
            cells = {c.name for c in get_study(name).cells(size)} - ({"nu-2"} if size == "small" else set())
            assert cells <= set(paper_rows(name, size)), (name, size)
    assert paper_rows("nu", "small")["nu-1"] == paper_rows("nu", "paper")["nu-10"]  # ν by its share of k1
    assert paper_rows("beyond", "small") == {}
    small, paper = paper_rows("uncertainty", "small"), paper_rows("uncertainty", "paper")
    assert small["fltp-au/f2-0.6"] == paper["fltp-au/f2-0.3"]  # the same role: the larger f2 of two


def test_paper_table_sets_relative_changes_side_by_side() -> None:
    rows = {"ref": PaperRow("Ref", 1.0, 2.0, 0.1), "x": PaperRow("X", 0.9, 1.0, 0.1)}
    final = pd.DataFrame([{"cell": c, "seed": s, "minADE": v + s, "minFDE": 2 * (v + s)}
                          for c, v in (("ref", 1.0), ("x", 2.0), ("other", 5.0)) for s in (0, 2)]
                         + [{"cell": "x", "seed": 9, "minADE": 100.0, "minFDE": 100.0}])  # a seed ref lacks
    table = paper_table(final, rows, lambda c: "ref", ["ref", "x", "other"]).set_index("cell")
    assert list(table.index) == ["ref", "x"]  # no paper row, no line
    assert table.loc["x", "paper Δ minADE / minFDE"] == "-10.0 % / -50.0 %"
    assert table.loc["x", "here minADE / minFDE"] == "3.000 / 6.000" and table.loc["x", "seeds"] == 2  # shared seeds
    assert table.loc["x", "here Δ minADE / minFDE"] == "+50.0 % / +50.0 %" and table.loc["ref", "here Δ minADE / minFDE"] == ""


def test_central_cells_use_train_central_on_the_federated_manifest() -> None:
    from fltp_flower.experiments.jobs import Job

    cells = {c.name: c for c in get_study("fl-vs-local").cells("small")}
    local = cells["client0-without-fl"]
    assert local.central and not cells["fltp"].central and local.length == local.config["epochs"]
    cmd = Job(local, 1, __import__("pathlib").Path("x.csv")).command(manifest="/m.json", out="/o")
    assert cmd[1] == "train-central" and cmd[cmd.index("--manifest") + 1] == "/m.json"
    assert cmd[cmd.index("--client") + 1] == "0" and cmd[cmd.index("--seed") + 1] == "1"
    assert "--client" not in Job(cells["centralized"], 1, __import__("pathlib").Path("x.csv")).command()


def test_central_cells_take_constant_velocity_from_their_seeds_federated_runs() -> None:
    rows = [  # seed 1: both federated runs agree on CV; seed 2: they do not (another validation set); seed 3: none
        {"cell": "fltp", "seed": 1, "round": 16, "minADE": 2.0, "minFDE": 4.0, "cv/minADE": 4.5, "cv/minFDE": 9.0},
        {"cell": "random", "seed": 1, "round": 16, "minADE": 2.2, "minFDE": 4.4, "cv/minADE": 4.5, "cv/minFDE": 9.0},
        {"cell": "fltp", "seed": 2, "round": 16, "minADE": 2.0, "minFDE": 4.0, "cv/minADE": 4.5, "cv/minFDE": 9.0},
        {"cell": "random", "seed": 2, "round": 16, "minADE": 2.0, "minFDE": 4.0, "cv/minADE": 4.9, "cv/minFDE": 9.9},
    ] + [{"cell": "central", "seed": seed, "round": 12, "minADE": m, "minFDE": 2 * m}
         for seed, m in ((1, 5.0), (2, 1.0), (3, 1.0))]
    rows = [{**r, "MR": 0.5} for r in rows]
    out = _central_cv(pd.DataFrame(rows), {"central"}).set_index(["cell", "seed"])
    assert out.loc[("central", 1), "cv/minADE"] == 4.5 and out.loc[("central", 1), "cv/minFDE"] == 9.0
    assert np.isnan(out.loc[("central", 2), "cv/minADE"]) and np.isnan(out.loc[("central", 3), "cv/minFDE"])
    assert out.loc[("random", 2), "cv/minADE"] == 4.9  # federated rows untouched
    table = summary_table(final_rows(out.reset_index()), lambda c: "fltp", ["fltp", "central"]).set_index("cell")
    assert table.loc["central", "beats CV"] == "0/1"  # seed 1 only (5.0 > 4.5); seeds 2 and 3 have no CV
    only_unknown = out.reset_index().query("not (cell == 'central' and seed == 1)")
    table = summary_table(final_rows(only_unknown), lambda c: "fltp", ["fltp", "central"]).set_index("cell")
    assert table.loc["central", "beats CV"] == "n/a"


def test_stratum_table_gives_each_cells_mean_per_validation_stratum_beside_constant_velocity() -> None:
    rows = []
    for seed in (1, 2):
        for cell, base in (("train-E", 5.0), ("train-H", 3.0)):
            row = {"cell": cell, "seed": seed, "round": 16}
            for i, s in enumerate("EMH"):
                row |= {f"minADE/{s}": base + i + seed / 10, f"minFDE/{s}": 2 * (base + i) + seed / 10,
                        f"cv/minADE/{s}": 4.0 + seed, f"cv/minFDE/{s}": 8.0 + seed}
            rows.append(row)
    table = stratum_table(pd.DataFrame(rows), ["train-E", "train-H", "absent"]).set_index("cell")
    assert list(table.index) == ["train-E", "train-H", "constant velocity"]
    assert table.loc["train-E", "E"] == "5.15 / 10.15" and table.loc["train-H", "H"] == "5.15 / 10.15"
    assert table.loc["constant velocity", "M"] == "5.50 / 9.50" and table.loc["constant velocity", "seeds"] == 2


def test_missing_and_torn_logs_are_not_finished(tmp_path) -> None:
    study = get_study("smoke")
    todo = jobs(study, "smoke", None, tmp_path)
    assert len(todo) == 3 and all(not is_finished(j.log, j.cell.length) for j in todo)
    todo[0].log.parent.mkdir(parents=True)
    todo[0].log.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 40)
    assert not is_finished(todo[0].log, 2)
    csv = tmp_path / "metrics.csv"
    csv.write_text("epoch,minADE\n1,3.0\n2,2.5\n")
    assert is_finished(csv, 2) and not is_finished(csv, 3)


def test_the_fleet_size_gives_selection_room_as_issue_26_asks() -> None:
    """`decisive` at `fleet`: C >= 50, f1 = 0.1, alpha = 0.1, >= 500 validation scenes, from a random model, the
    same config but the strategy for every cell (distinct run keys), nu = floor(k1 / 2)."""
    from fltp_flower.experiments.studies import PILOT_SEEDS, get_study

    study = get_study("decisive")
    cells = study.cells("fleet")
    assert [c.name for c in cells] == ["random", "high-loss", "fltp-dr"]
    for cell in cells:
        cfg = cell.run_config(PILOT_SEEDS[0])
        assert cell.clients >= 50 and cfg["f1"] == 0.1 and cfg["alpha"] == 0.1 and cfg["val-size"] >= 500
        assert cfg.get("init", "") == "" and cfg["data"] == "synthetic:large"
    k1 = int(0.1 * cells[0].clients)
    assert cells[2].config["nu"] == k1 // 2
    assert len({c.key(PILOT_SEEDS[0]) for c in cells}) == 3
    with pytest.raises(ValueError, match="unknown size"):
        get_study("selection").cells("huge")
