"""A study's round logs -> `results.csv`, paired statistics, `results.md` and figures (through `viz`).

Statistics: per cell, the mean ± sd (ddof = 1) over seeds of the final round's metrics; per cell against the
study's reference cell, the paired difference (same seed = same partition and initial model) with a 95 %
paired-t interval. A difference is "distinguishable" when that interval excludes 0 (needs ≥ 2 seeds).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from fltp_flower.data.files import atomic_write_text
from fltp_flower.experiments.diagnostics import overlap_table, spread_table
from fltp_flower.experiments.jobs import Job, jobs
from fltp_flower.experiments.paper import PaperRow, paper_rows
from fltp_flower.experiments.registered import paired_interval
from fltp_flower.experiments.studies import Study
from fltp_flower.experiments.tables import per_seed_table

if TYPE_CHECKING:
    from viz.load import RunData

METRICS = ("minADE", "minFDE", "MR")
CV_PREFIX = "cv/"


def collect(todo: list[Job], runs: Mapping[Path, RunData] | None = None) -> pd.DataFrame:
    """One row per cell × seed × evaluated round: cell, seed, round, every eval metric; constant velocity
    (`cv/*`, from the round-0 evaluation) repeated on every row of its run. Missing logs are skipped; `runs`
    (log path -> `viz.load.load_run` result) saves reading a round log again."""
    from viz.load import load_run

    rows = []
    for job in todo:
        if not job.log.exists():
            continue
        if job.cell.central:  # metrics.csv of `fltp train-central`: one row per epoch
            for rec in pd.read_csv(job.log).to_dict("records"):
                rows.append({"cell": job.cell.name, "seed": job.seed, "round": int(rec.pop("epoch")), **rec})
            continue
        ev = (runs[job.log] if runs and job.log in runs else load_run(job.log)).eval
        cv_cols = [c for c in ev.columns if c.startswith(CV_PREFIX)]
        cv_rows = ev[cv_cols].dropna(how="all")
        cv = dict(cv_rows.iloc[0]) if not cv_rows.empty else {}
        for rec in ev.drop(columns=cv_cols).to_dict("records"):
            rows.append({"cell": job.cell.name, "seed": job.seed, **rec, **cv})
    return _central_cv(pd.DataFrame(rows), {j.cell.name for j in todo if j.cell.central})


def _central_cv(results: pd.DataFrame, central: set[str]) -> pd.DataFrame:
    """Constant velocity for the rows of `central` cells: a `train-central` cell validates on the validation set
    of the manifest its seed's federated runs use, so its CV is theirs — taken when those runs agree on it."""
    cv_cols = [c for c in results.columns if c.startswith(CV_PREFIX)]
    if not central or not cv_cols:
        return results
    is_central = results["cell"].isin(central)
    for seed, federated in results[~is_central].groupby("seed"):
        values = federated[cv_cols].dropna(how="all").drop_duplicates()
        if len(values) == 1:
            results.loc[is_central & (results["seed"] == seed), cv_cols] = values.iloc[0].to_numpy()
    return results


def final_rows(results: pd.DataFrame) -> pd.DataFrame:
    """Each run's last evaluated round."""
    if results.empty:
        return results
    last = results.groupby(["cell", "seed"])["round"].transform("max")
    return results[results["round"] == last].reset_index(drop=True)


def beats_cv(rows: pd.DataFrame) -> pd.Series:
    """(rows,) bool: does each row's model beat constant velocity on both minADE and minFDE?"""
    return (rows["minADE"] < rows[f"{CV_PREFIX}minADE"]) & (rows["minFDE"] < rows[f"{CV_PREFIX}minFDE"])


def summary_table(final: pd.DataFrame, reference_of: Callable[[str], str], order: list[str]) -> pd.DataFrame:
    """Per cell: seeds, mean ± sd of METRICS, CV's minADE/minFDE, how many seeds beat CV on both, and the
    paired difference (minADE, minFDE) to its reference cell `reference_of(cell)` with its interval."""
    out = []
    for cell in order:
        reference = reference_of(cell)
        ref = final[final["cell"] == reference].set_index("seed")
        g = final[final["cell"] == cell].set_index("seed")
        if g.empty:
            continue
        row: dict[str, object] = {"cell": cell, "seeds": len(g)}
        for m in METRICS:
            sd = g[m].std(ddof=1) if len(g) > 1 else float("nan")
            row[m] = f"{g[m].mean():.3f} ± {sd:.3f}" if len(g) > 1 else f"{g[m].mean():.3f}"
        for m in ("minADE", "minFDE"):
            if f"{CV_PREFIX}{m}" in g:
                row[f"CV {m}"] = f"{g[f'{CV_PREFIX}{m}'].mean():.3f}"
        if "cv/minADE" in g and "cv/minFDE" in g:
            known = g[g["cv/minADE"].notna() & g["cv/minFDE"].notna()]
            row["beats CV"] = f"{int(beats_cv(known).sum())}/{len(known)}" if len(known) else "n/a"
        if cell != reference and not ref.empty:
            a, b = paired_runs(final, cell, reference)
            row["reference"] = reference
            for m in ("minADE", "minFDE"):
                row[f"Δ{m}"] = delta_text(a[m].to_numpy() - b[m].to_numpy())
        out.append(row)
    return pd.DataFrame(out)


STRATA = ("E", "M", "H")


def stratum_table(final: pd.DataFrame, order: list[str]) -> pd.DataFrame:
    """Per cell: seeds and, per validation stratum, the mean over seeds of the final minADE / minFDE; a last row
    for constant velocity on the same scenes (mean over the seeds of the cells shown)."""
    out = []
    for cell in order:
        g = final[final["cell"] == cell]
        if g.empty:
            continue
        row: dict[str, object] = {"cell": cell, "seeds": len(g)}
        for s in STRATA:
            if f"minADE/{s}" in g and f"minFDE/{s}" in g:
                row[s] = f"{g[f'minADE/{s}'].mean():.2f} / {g[f'minFDE/{s}'].mean():.2f}"
        out.append(row)
    cv_cols = [f"cv/{m}/{s}" for s in STRATA for m in ("minADE", "minFDE")]
    if out and all(c in final for c in cv_cols):
        cv = final[final["cell"].isin(order)].groupby("seed")[cv_cols].first()  # one validation set per seed
        out.append({"cell": "constant velocity", "seeds": len(cv),
                    **{s: f"{cv[f'cv/minADE/{s}'].mean():.2f} / {cv[f'cv/minFDE/{s}'].mean():.2f}" for s in STRATA}})
    return pd.DataFrame(out)


def _stratum_section(study: Study, final: pd.DataFrame, order: list[str]) -> list[str]:
    if not study.by_stratum:
        return []
    table = stratum_table(final, order)
    if table.empty:
        return []
    intro = ("Per validation stratum (Easy / Moderate / Hard thirds of the validation set): final minADE / minFDE "
             "(m), mean over seeds.")
    return [intro, "", markdown_table(table), ""]


def round_table(results: pd.DataFrame, reference_of: Callable[[str], str], order: list[str]) -> pd.DataFrame:
    """`summary_table`'s means and paired differences (minADE, minFDE) at every evaluated round ≥ 1, one row per
    round × cell, rounds ascending."""
    cols = ["cell", "seeds", "minADE", "minFDE", "ΔminADE", "ΔminFDE"]
    parts = []
    for rnd in sorted(r for r in results["round"].unique() if r >= 1):
        table = summary_table(results[results["round"] == rnd], reference_of, order)
        parts.append(table.reindex(columns=cols).assign(round=int(rnd)))
    return pd.concat(parts, ignore_index=True)[["round", *cols]] if parts else pd.DataFrame(columns=["round", *cols])


def first_round_beating_cv(results: pd.DataFrame, order: list[str]) -> pd.DataFrame:
    """Per cell, each seed's first evaluated round ≥ 1 whose model beats constant velocity on both minADE and
    minFDE, in seed order ("a / b"; "never" where no round does, "n/a" without CV)."""
    out = []
    for cell in order:
        g = results[(results["cell"] == cell) & (results["round"] >= 1)]
        if g.empty:
            continue
        each = []
        for _, run in g.groupby("seed"):  # groupby sorts by seed
            if "cv/minADE" not in run or run["cv/minADE"].isna().all():
                each.append("n/a")
                continue
            beats = run[beats_cv(run)]
            each.append(str(int(beats["round"].min())) if len(beats) else "never")
        out.append({"cell": cell, "seeds": " / ".join(str(s) for s in sorted(g["seed"].unique())),
                    "first round beating CV": " / ".join(each)})
    return pd.DataFrame(out)


def _round_section(study: Study, results: pd.DataFrame, order: list[str]) -> list[str]:
    if not study.by_round:
        return []
    table = round_table(results, lambda c: study.reference_of(c, order), order)
    if table.empty:
        return []
    return [("Every evaluated round (a claim on convergence): mean over seeds and the paired difference to the "
             "reference cell at that round (95 % paired t, `*` where it excludes 0); then each seed's first "
             "evaluated round whose model beats constant velocity on both minADE and minFDE."), "",
            markdown_table(table), "", markdown_table(first_round_beating_cv(results, order)), ""]


def paired_runs(final: pd.DataFrame, cell: str, other: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The final rows of `cell` and of `other` (indexed by seed) on the seeds both have, in seed order."""
    mine, theirs = (final[final["cell"] == c].set_index("seed") for c in (cell, other))
    seeds = sorted(set(mine.index) & set(theirs.index))
    return mine.loc[seeds], theirs.loc[seeds]


def delta_text(diff: np.ndarray) -> str:
    """"mean [low, high]" of paired differences (95 % paired t), " *" appended where the interval excludes 0;
    "mean (1 seed)" for a single pair."""
    if diff.shape[0] == 0:
        return "no common seed"
    mean, lo, hi = paired_interval(diff)
    if math.isnan(lo):
        return f"{mean:+.3f} (1 seed)"
    return f"{mean:+.3f} [{lo:+.3f}, {hi:+.3f}]" + (" *" if lo > 0 or hi < 0 else "")


def pair_table(final: pd.DataFrame, pairs: list[tuple[str, str]]) -> pd.DataFrame:
    """Per (cell, other) with a common seed: the paired differences cell − other of minADE and minFDE over the
    seeds both have (`delta_text`)."""
    out = []
    for cell, other in pairs:
        a, b = paired_runs(final, cell, other)
        if a.empty:
            continue
        row: dict[str, object] = {"cell": cell, "against": other, "seeds": len(a)}
        for m in ("minADE", "minFDE"):
            row[f"Δ{m}"] = delta_text(a[m].to_numpy() - b[m].to_numpy())
        out.append(row)
    return pd.DataFrame(out)


def contender_table(final: pd.DataFrame, contender: str, order: list[str]) -> pd.DataFrame:
    """Paired differences (minADE, minFDE) of each `contender` cell ("<contender>/<group>" or "<contender>")
    against every other cell of the same group (same part after "/"), over the seeds both have: the test of a
    claim that the contender is best, against each alternative rather than the reference alone."""
    have = set(final["cell"])
    pairs = [(cell, other) for cell in order if cell.partition("/")[0] == contender and cell in have
             for other in order if other != cell and other.partition("/")[2] == cell.partition("/")[2]]
    return pair_table(final, pairs)


SERVER_PHASES = ("select_s", "aggregate_s", "eval_s", "checkpoint_s", "log_s")


def run_cost(timing: pd.DataFrame) -> dict[str, float]:
    """One run's cost from `RunData.timing`, summed over rounds ≥ 1 (a phase a round did not log counts 0):
    rounds, client value queries (loss / NLL / AU asks) and the seconds of the query phase, the training phase,
    the server-side phases (SERVER_PHASES) and every logged phase. All NaN for a log without timing records
    (logs written before the topic existed)."""
    t = timing[timing["round"] >= 1]
    names = ["rounds", "client queries", "query s", "training s", "server-side s", "all phases s"]
    if t.empty:
        return dict.fromkeys(names, float("nan"))

    def seconds(cols: list[str]) -> float:
        return float(np.nansum(t[[c for c in cols if c in t]].to_numpy(float)))

    values = [float(len(t)), float(t["queries"].sum()), seconds(["query_s"]), seconds(["train_s"]),
              seconds(list(SERVER_PHASES)), seconds([c for c in t.columns if c.endswith("_s")])]
    return dict(zip(names, values))


def cost_table(timings: list[tuple[str, int, pd.DataFrame]], order: list[str]) -> pd.DataFrame:
    """Per cell, `run_cost` of each seed's run in seed order ("a / b"; "n/a" for a log without timing).
    `timings`: (cell, seed, `RunData.timing`) per federated run."""
    return per_seed_table(timings, order, run_cost, {})


def _cost_section(timings: list[tuple[str, int, pd.DataFrame]], order: list[str]) -> list[str]:
    table = cost_table(timings, order)
    if table.empty:
        return []
    return [("What each run cost, per seed (rounds ≥ 1 of the round logs' `/fl/round/timing` and "
             "`/fl/round/candidates`): client value queries (loss / NLL / AU asks) and wall-clock seconds by phase "
             "as the server saw them. Times depend on what else ran on the machine at the time; queries do not."),
            "", markdown_table(table), ""]


def run_privacy(privacy: pd.DataFrame) -> dict[str, float]:
    """One DP run's privacy spent, from `RunData.privacy`: rounds accounted, ε at δ after the last of them, and
    δ. NaN without records (no DP, or an aggregator without an accountant)."""
    if privacy.empty:
        return dict.fromkeys(["accounted rounds", "ε", "δ"], float("nan"))
    last = privacy.sort_values("round").iloc[-1]
    return {"accounted rounds": float(len(privacy)), "ε": float(last["epsilon"]), "δ": float(last["delta"])}


def privacy_section(privacy: list[tuple[str, int, pd.DataFrame]], order: list[str]) -> list[str]:
    runs = [r for r in privacy if not r[2].empty]
    if not runs:
        return []
    table = per_seed_table(runs, order, run_privacy, {"ε": 2, "δ": 6})
    return [("Privacy of the updates, per seed (DP cells; `/fl/round/update-privacy`): Flower's RDP accountant's "
             "cumulative ε at δ after the last round, without amplification by sampling (the selected clients are "
             "not a uniform sample: docs/threat-model.md §5)."), "", markdown_table(table), ""]


def run_corpus(clients: pd.DataFrame) -> dict[str, float]:
    """What one run trained on, from `RunData.clients` (id, num_examples, kappa_mean): clients, training
    scenes (sum of K_c) and their mean complexity (the K_c-weighted mean of κ̄_c). NaN without client records."""
    if clients.empty:
        return {"clients": float("nan"), "training scenes": float("nan"), "mean κ": float("nan")}
    k = clients["num_examples"].to_numpy(float)
    mean_kappa = float((k * clients["kappa_mean"].to_numpy(float)).sum() / k.sum()) if k.sum() > 0 else float("nan")
    return {"clients": float(len(clients)), "training scenes": float(k.sum()), "mean κ": mean_kappa}


def corpus_table(corpora: list[tuple[str, int, pd.DataFrame]], order: list[str]) -> pd.DataFrame:
    """Per cell, `run_corpus` of each seed's run in seed order ("a / b"; "n/a" where a log has no client
    records). `corpora`: (cell, seed, `RunData.clients`) per federated run."""
    return per_seed_table(corpora, order, run_corpus, {"mean κ": 3})


def _corpus_section(corpora: list[tuple[str, int, pd.DataFrame]], order: list[str]) -> list[str]:
    table = corpus_table(corpora, order)
    if table.empty:
        return []
    return [("What each run trained on, per seed (the federation's data: every client in the round log's "
             "`/fl/clients`, selected or not): the clients, their training scenes (sum of K_c) and the scenes' mean "
             "complexity (K_c-weighted mean of κ̄_c). Cells that differ here differ in more than the setting they "
             "name."), "", markdown_table(table), ""]


def _selection_section(runs: list[tuple[str, int, pd.DataFrame]], order: list[str]) -> list[str]:
    """The selection diagnostics (`diagnostics.py`): whom each rule trained, and how much two rules overlap."""
    spread, overlap = spread_table(runs, order), overlap_table(runs, order)
    if spread.empty:
        return []
    lines = [("Whom each run trained, per seed (rounds ≥ 1 of `/fl/round/selection`): the distinct clients trained "
              "and the largest share of rounds one client trained in."), "", markdown_table(spread), ""]
    if not overlap.empty:
        lines += [("How much two cells of the same group train the same vehicles: per seed, the mean over rounds of "
                   "the Jaccard index |A ∩ B| / |A ∪ B| of their selected sets (1 = the same clients every round)."),
                  "", markdown_table(overlap), ""]
    return lines


def markdown_table(df: pd.DataFrame) -> str:
    """The table as markdown (NaN as an empty cell)."""
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(v) if not (isinstance(v, float) and math.isnan(v)) else "" for v in r) + " |"
              for r in df.itertuples(index=False)]
    return "\n".join(lines)


def paper_table(final: pd.DataFrame, rows: Mapping[str, PaperRow], reference_of: Callable[[str], str],
                order: list[str]) -> pd.DataFrame:
    """Per cell that has runs and a paper row: the paper's setting and minADE / minFDE / MR, the paper's change
    relative to the reference cell's row (%), and here the mean minADE / minFDE over the seeds the cell shares
    with its reference cell (all its seeds for the reference itself) with the same relative change over those
    seeds, so that a seed one of them lacks does not pass for a method effect."""
    def rel(value: float, ref: float) -> str:
        return f"{100 * (value / ref - 1):+.1f} %"

    out = []
    for cell in order:
        g = final[final["cell"] == cell].set_index("seed")
        if cell not in rows or g.empty:
            continue
        paper, ref_cell = rows[cell], reference_of(cell)
        ref_paper, compare = rows.get(ref_cell), cell != ref_cell
        mine, theirs = paired_runs(final, cell, ref_cell)  # the reference itself: all its seeds
        seeds = list(mine.index)
        here = (f"{rel(mine['minADE'].mean(), theirs['minADE'].mean())} / "
                f"{rel(mine['minFDE'].mean(), theirs['minFDE'].mean())}") if compare and seeds else ""
        out.append({
            "cell": cell, "paper setting": paper.setting,
            "paper minADE / minFDE / MR": f"{paper.minADE:.3f} / {paper.minFDE:.3f} / {paper.MR:.3f}",
            "paper Δ minADE / minFDE": (f"{rel(paper.minADE, ref_paper.minADE)} / {rel(paper.minFDE, ref_paper.minFDE)}"
                                        if compare and ref_paper is not None else ""),
            "seeds": len(seeds),
            "here minADE / minFDE": (f"{mine['minADE'].mean():.3f} / {mine['minFDE'].mean():.3f}" if seeds else ""),
            "here Δ minADE / minFDE": here,
        })
    return pd.DataFrame(out)


def _paper_section(study: Study, size: str, final: pd.DataFrame, order: list[str]) -> list[str]:
    """The report's lines setting the cells beside the paper's numbers (none where the paper has none)."""
    rows = paper_rows(study.name, size)
    table = paper_table(final, rows, lambda c: study.reference_of(c, order), order)
    if table.empty:
        return []
    sources = "; ".join(sorted({rows[c].table for c in table["cell"]}))
    return [(f"Beside the paper ({sources}). Its numbers come from real Argoverse, 100 clients and up to 250 rounds, "
             f"so compare the change relative to the reference cell (`{study.reference}` of the same group; here: "
             "the change of the means over the seeds both cells have), not the values:"), "", markdown_table(table), ""]


def _contender_section(study: Study, final: pd.DataFrame, order: list[str]) -> list[str]:
    """The report's lines on `study.contender` against each other method (none without a contender)."""
    table = contender_table(final, study.contender, order) if study.contender else pd.DataFrame()
    if table.empty:
        return []
    return [(f"`{study.contender}` against each other method of its group (paired over the seeds both have; "
            "95 % paired-t interval, `*` where it excludes 0; no correction for the number of comparisons):"), "",
            markdown_table(table), ""]


def _pairs_section(study: Study, final: pd.DataFrame) -> list[str]:
    """The report's lines on the study's own paired comparisons (`Study.pairs`; none without)."""
    table = pair_table(final, list(study.pairs))
    if table.empty:
        return []
    return [("The study's own paired comparisons (cell − against, over the seeds both have; 95 % paired-t "
             "interval, `*` where it excludes 0):"), "", markdown_table(table), ""]


def outcome_diffs(final: pd.DataFrame, cell: str, other: str) -> np.ndarray:
    """(seeds,) the registered outcome of `cell` − `other` over the seeds both have (none for an empty `final`)."""
    from fltp_flower.experiments.registered import OUTCOME

    if final.empty:
        return np.zeros(0)
    a, b = paired_runs(final, cell, other)
    return (a[OUTCOME] - b[OUTCOME]).to_numpy()


def registered_diffs(study: Study, final: pd.DataFrame) -> dict[str, list[float]]:
    """{"contender − reference": per-seed differences of the registered outcome} over `Study.registered`."""
    return {f"{cell} − {other}": outcome_diffs(final, cell, other).tolist() for cell, other in study.registered}


def final_results(study: Study, size: str, seeds: list[int] | None, root: Path) -> pd.DataFrame:
    """The final-round rows of the study's finished federated runs under `root` (as the report reads them)."""
    from viz.load import load_run

    todo = jobs(study, size, seeds, root)
    federated = [j for j in todo if j.log.exists() and not j.cell.central]
    return final_rows(collect(todo, {j.log: load_run(j.log) for j in federated}))


def _registered_section(study: Study, final: pd.DataFrame) -> list[str]:
    """The registered test (docs/preregistration.md) on `Study.registered` (none without)."""
    from fltp_flower.experiments import registered as reg

    if not study.registered:
        return []
    diffs = registered_diffs(study, final)
    table = pd.DataFrame(reg.registered_rows(diffs))
    return [(f"The registered test (docs/preregistration.md): {reg.OUTCOME} at the final round, paired t over "
             f"the seeds both cells have, Holm's correction over these {len(diffs)} comparisons, TOST with margin "
             f"±{reg.MARGIN_M:.2f} m; lower is better, so *holds* means the contender is better:"), "",
            markdown_table(table), ""]


def write_report(study: Study, size: str, seeds: list[int] | None, root: Path) -> Path:
    """results.csv, results.md and figures (curves.png, selection-<cell>.png) in `<root>/<study>/<size>/`,
    rebuilt from the round logs alone. Returns the results.md path."""
    from viz._style import save_figure
    from viz.curves import curves_figure
    from viz.load import load_run

    todo = jobs(study, size, seeds, root)
    folder = root / study.name / size
    federated = [j for j in todo if j.log.exists() and not j.cell.central]
    loaded = {j.log: load_run(j.log) for j in federated}  # each round log read once
    results = collect(todo, loaded)
    if results.empty:
        raise FileNotFoundError(f"{folder}: no finished round logs of study {study.name!r} at size {size!r}")
    atomic_write_text(folder / "results.csv", results.to_csv(index=False))
    order = [c.name for c in study.cells(size)]
    final = final_rows(results)
    table = summary_table(final, lambda c: study.reference_of(c, order), order)
    runs = [loaded[j.log] for j in federated]
    save_figure(curves_figure(runs), folder / "curves.png")
    figures = ["curves.png"]
    if any(not r.selection.empty for r in runs):
        from viz.selection import selection_figure

        first = {}
        for job, run in zip(federated, runs):
            first.setdefault(job.cell.name, run)
        for cell, run in first.items():
            if run.selection.empty:
                continue
            name = f"selection-{cell.replace('/', '-')}.png"
            save_figure(selection_figure(run), folder / name)
            figures.append(name)
    done = results.groupby(["cell", "seed"]).ngroups
    text = "\n".join([
        f"# Study `{study.name}` — size `{size}`", "", study.description, "",
        (f"{done} of {len(todo)} runs finished (cells × seeds). Final round; mean ± sd over seeds; Δ = paired "
         f"difference to the reference cell (`{study.reference}` of the same group; same seed: same partition "
         "and initial model) with a 95 % paired-t interval, `*` where it excludes 0. CV = constant velocity on "
         "the same validation scenes."), "",
        markdown_table(table), "", *_registered_section(study, final), *_stratum_section(study, final, order), *_round_section(study, results, order),
        *_contender_section(study, final, order),
        *_pairs_section(study, final),
        *_corpus_section([(j.cell.name, j.seed, loaded[j.log].clients) for j in federated], order),
        *_cost_section([(j.cell.name, j.seed, loaded[j.log].timing) for j in federated], order),
        *privacy_section([(j.cell.name, j.seed, loaded[j.log].privacy) for j in federated], order),
        *_selection_section([(j.cell.name, j.seed, loaded[j.log].selection) for j in federated], order),
        *_paper_section(study, size, final, order),
        "Figures: " + ", ".join(f"[{f}]({f})" for f in figures), "",
        f"Rebuilt by `fltp experiment report {study.name} --size {size}` from the round logs in this folder.", "",
    ])
    path = folder / "results.md"
    atomic_write_text(path, text)
    return path
