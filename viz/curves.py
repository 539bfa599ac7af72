"""Convergence curves: minADE / minFDE / MR / train loss against round, one line per config (strategy ...),
the mean over seeds with a ± one-standard-deviation band where several seeds share a config, and constant
velocity on the same validation scenes as a dashed line (the round-0 evaluation's `cv/<metric>`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from viz._style import Figure, plt
from viz.load import RunData, group_labels, metrics_long

CURVE_METRICS = ("minADE", "minFDE", "MR", "train_loss")


def seed_summary(runs: Sequence[RunData], metrics: Sequence[str] = CURVE_METRICS) -> pd.DataFrame:
    """group, label, metric, round, mean, std (ddof=1; 0 for one seed), n (seeds with that round)."""
    long = metrics_long(list(runs))
    long = long[long["metric"].isin(metrics)]
    labels = group_labels(list(runs))
    out = (
        long.groupby(["group", "metric", "round"])["value"]
        .agg(mean="mean", std=lambda v: float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, n="count")
        .reset_index()
    )
    out["label"] = out["group"].map(labels)
    return out


def constant_velocity(runs: Sequence[RunData], metric: str) -> float | None:
    """The mean over `runs` of their logged constant-velocity `metric` (None when no run logged it)."""
    key = f"cv/{metric}"
    values = [float(v) for r in runs if key in r.eval.columns for v in r.eval[key].dropna()]
    return float(np.mean(values)) if values else None


def curves_figure(runs: Sequence[RunData], metrics: Sequence[str] = CURVE_METRICS) -> Figure:
    """One panel per metric; each config's mean over seeds, shaded mean ± std."""
    summary = seed_summary(runs, metrics)
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.6), squeeze=False)
    for ax, metric in zip(axes[0], metrics):
        part = summary[summary["metric"] == metric]
        for label, g in part.groupby("label", sort=True):
            g = g.sort_values("round")
            n = int(g["n"].max())
            (line,) = ax.plot(
                g["round"], g["mean"], marker="o", ms=3, label=f"{label} (n={n})" if n > 1 else label
            )
            if n > 1:
                ax.fill_between(
                    g["round"],
                    g["mean"] - g["std"],
                    g["mean"] + g["std"],
                    color=line.get_color(),
                    alpha=0.2,
                    linewidth=0,
                )
        cv = constant_velocity(runs, metric)
        if cv is not None:
            ax.axhline(cv, color="0.35", linestyle="--", linewidth=1.2, label="constant velocity")
        ax.set(title=("train loss" if metric == "train_loss" else f"val {metric}"), xlabel="round")
        ax.grid(alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.1 if handles else 0, 1, 1))
    return fig
