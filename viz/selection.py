"""How often each client was selected, against its mean complexity κ̄_c and its data size."""

from __future__ import annotations

import numpy as np
import pandas as pd

from viz._style import Figure, plt
from viz.load import RunData


def selection_frequency(run: RunData) -> pd.DataFrame:
    """id, num_examples, kappa_mean, city, selected (rounds), frequency (selected / rounds with a selection),
    top_rule (the rule that chose it most often, "" if never)."""
    sel = run.selection
    rounds = max(int(sel["round"].nunique()), 1) if not sel.empty else 1
    counts = (
        sel.groupby("id").size().rename("selected")
        if not sel.empty
        else pd.Series(dtype=int, name="selected")
    )
    top = (
        sel.groupby("id")["rule"].agg(lambda r: r.value_counts().index[0]).rename("top_rule")
        if not sel.empty
        else pd.Series(dtype=str, name="top_rule")
    )
    clients = run.clients.copy()
    if clients.empty:  # no /fl/clients message: the ids seen in the selections
        clients = pd.DataFrame(
            {
                "id": sorted(sel["id"].unique()) if not sel.empty else [],
                "num_examples": np.nan,
                "kappa_mean": np.nan,
                "city": "",
            }
        )
    out = clients.merge(counts, left_on="id", right_index=True, how="left").merge(
        top, left_on="id", right_index=True, how="left"
    )
    out["selected"] = out["selected"].fillna(0).astype(int)
    out["top_rule"] = out["top_rule"].fillna("")
    out["frequency"] = out["selected"] / rounds
    return out.sort_values("id").reset_index(drop=True)


def selection_figure(run: RunData) -> Figure:
    """Two panels: selection frequency vs κ̄_c and vs num_examples; colour = the most frequent rule."""
    freq = selection_frequency(run)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    rules = sorted(r for r in freq["top_rule"].unique())
    cmap = plt.get_cmap("tab10")
    for ax, column, label in (
        (axes[0], "kappa_mean", "client mean complexity κ̄_c"),
        (axes[1], "num_examples", "client examples"),
    ):
        for i, rule in enumerate(rules):
            g = freq[freq["top_rule"] == rule]
            ax.scatter(
                g[column],
                g["frequency"],
                s=40,
                color=cmap(i % 10),
                edgecolor="k",
                linewidth=0.4,
                label=rule or "never selected",
            )
        for _, row in freq.iterrows():
            ax.annotate(
                str(int(row["id"])),
                (row[column], row["frequency"]),
                fontsize=7,
                xytext=(3, 3),
                textcoords="offset points",
            )
        ax.set(xlabel=label)
        ax.grid(alpha=0.3)
    rounds = int(run.selection["round"].nunique()) if not run.selection.empty else 0
    axes[0].set_ylabel(f"fraction of {rounds} rounds selected")
    axes[0].legend(fontsize=8, title="rule", title_fontsize=8)
    fig.suptitle(f"{run.strategy}: client selection ({run.name})", fontsize=10)
    fig.tight_layout()
    return fig
