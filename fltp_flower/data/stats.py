"""Per-client partition statistics: sizes and stratum histograms, as a table and a heatmap PNG."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from fltp_flower.data.manifest import Manifest
from fltp_flower.data.partition import STRATA


def client_strata(manifest: Manifest, meta: pd.DataFrame) -> pd.DataFrame:
    """Rows = client ids; columns: city, size, and the count of scenes per stratum E/M/H."""
    stratum_of = meta[meta["split"] == "train"].drop_duplicates("seq_id").set_index("seq_id")["stratum"]
    rows = []
    for cid in sorted(manifest.clients):
        counts = stratum_of.reindex(manifest.clients[cid]).value_counts()
        rows.append({"client": cid, "city": manifest.client_city.get(cid, ""), "size": len(manifest.clients[cid]),
                     **{s: int(counts.get(s, 0)) for s in STRATA}})
    return pd.DataFrame(rows).set_index("client")


def heatmap(table: pd.DataFrame, path: Path, title: str = "") -> Path:
    """Client × stratum heatmap of the share of each client's scenes per stratum (counts annotated)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = table[list(STRATA)].to_numpy()
    share = counts / counts.sum(axis=1, keepdims=True).clip(min=1)
    fig, ax = plt.subplots(figsize=(4.0, max(2.0, 0.28 * len(table) + 1.2)))
    image = ax.imshow(share, aspect="auto", cmap="viridis", vmin=0.0, vmax=1.0)
    ax.set_xticks(range(len(STRATA)), ["Easy", "Moderate", "Hard"])
    ax.set_yticks(range(len(table)), [f"{c} ({table.loc[c, 'city']})" for c in table.index])
    if len(table) <= 40:
        for i in range(counts.shape[0]):
            for j in range(counts.shape[1]):
                ax.text(j, i, str(counts[i, j]), ha="center", va="center", fontsize=7,
                        color="white" if share[i, j] < 0.6 else "black")
    ax.set_xlabel("stratum")
    ax.set_ylabel("client (city)")
    ax.set_title(title or "scenes per client and stratum")
    fig.colorbar(image, ax=ax, label="share of client's scenes")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
