"""The paper's table layout: rows method × α, columns metric @ round, mean ± std over seeds."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from viz.load import RunData, metrics_long

TABLE_METRICS = ("minADE", "minFDE", "MR")


def results_table(
    runs: Sequence[RunData], rounds: Sequence[int], metrics: Sequence[str] = TABLE_METRICS
) -> pd.DataFrame:
    """One row per (method, alpha); columns "<metric>@<round>" (mean over seeds), "<metric>@<round> std"
    (ddof=1, NaN for one seed) and "seeds". A round a run did not evaluate is NaN."""
    long = metrics_long(list(runs))
    long = long[long["metric"].isin(metrics) & long["round"].isin(list(rounds))]
    keys = ["strategy", "alpha"]
    base = pd.DataFrame([{"strategy": r.strategy, "alpha": r.alpha, "seed": r.seed} for r in runs])
    rows = base.groupby(keys, dropna=False)["seed"].nunique().rename("seeds").reset_index()
    for rnd in rounds:
        for metric in metrics:
            part = long[(long["round"] == rnd) & (long["metric"] == metric)]
            stats = (
                part.groupby(keys, dropna=False)["value"]
                .agg(mean="mean", std=lambda v: float(np.std(v, ddof=1)) if len(v) > 1 else np.nan)
                .reset_index()
            )
            stats = stats.rename(columns={"mean": f"{metric}@{rnd}", "std": f"{metric}@{rnd} std"})
            rows = rows.merge(stats, on=keys, how="left")
    return rows.rename(columns={"strategy": "method"}).sort_values(["method", "alpha"]).reset_index(drop=True)


def to_markdown(
    table: pd.DataFrame, rounds: Sequence[int], metrics: Sequence[str] = TABLE_METRICS, digits: int = 3
) -> str:
    """A Markdown table: method | α | seeds | <metric>@<round> as "mean ± std"."""
    cols = [f"{m}@{r}" for r in rounds for m in metrics]
    lines = ["| method | α | seeds | " + " | ".join(cols) + " |", "|---|---|---|" + "---|" * len(cols)]
    for _, row in table.iterrows():
        cells = []
        for c in cols:
            mean, std = row.get(c, np.nan), row.get(f"{c} std", np.nan)
            cells.append(
                "–"
                if pd.isna(mean)
                else f"{mean:.{digits}f}" + ("" if pd.isna(std) else f" ± {std:.{digits}f}")
            )
        alpha = "IID" if pd.isna(row["alpha"]) or row["alpha"] <= 0 else f"{row['alpha']:g}"
        lines.append(f"| {row['method']} | {alpha} | {int(row['seeds'])} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
