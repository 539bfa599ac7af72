"""The client × stratum heatmap of a partition manifest.

Strata per seq id come from the corpus metadata table (`metadata.parquet`: columns seq_id, split, stratum):
given with --metadata, else `<manifest folder>/../metadata.parquet` (where `ensure_manifest` puts both).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from fltp_flower.data.complexity import read_metadata
from fltp_flower.data.errors import DataError
from fltp_flower.data.manifest import Manifest, read_manifest
from fltp_flower.data.partition import STRATA
from fltp_flower.data.stats import client_strata
from viz._style import Figure, plt


def default_metadata(manifest_path: str | Path) -> Path:
    return Path(manifest_path).resolve().parent.parent / "metadata.parquet"


def strata_counts(manifest: Manifest, metadata: pd.DataFrame) -> pd.DataFrame:
    """(clients × E/M/H) scene counts, index = client id; DataError-free: ids missing from the metadata
    are counted in a "?" column."""
    table = client_strata(manifest, metadata)
    counts = table[list(STRATA)].astype(int)
    unknown = table["size"] - counts.sum(axis=1)
    return counts.assign(**{"?": unknown}) if unknown.any() else counts


def load_partition(
    manifest_path: str | Path, metadata_path: str | Path | None = None
) -> tuple[Manifest, pd.DataFrame]:
    path = Path(metadata_path) if metadata_path else default_metadata(manifest_path)
    if not path.exists():
        raise DataError(path, "no corpus metadata table here; pass --metadata <corpus work>/metadata.parquet")
    return read_manifest(manifest_path), read_metadata(path)


def partition_figure(manifest: Manifest, metadata: pd.DataFrame) -> Figure:
    """Heatmap of scene counts per client (rows) and stratum (columns), with the numbers written in."""
    counts = strata_counts(manifest, metadata)
    values = counts.to_numpy(dtype=float)
    fig, ax = plt.subplots(figsize=(1.6 + 1.1 * counts.shape[1], 1.2 + 0.32 * max(len(counts), 1)))
    image = ax.imshow(values, aspect="auto", cmap="viridis")
    for (i, j), v in np.ndenumerate(values):
        ax.text(
            j,
            i,
            f"{int(v)}",
            ha="center",
            va="center",
            fontsize=7,
            color="white" if v < values.max() * 0.6 else "black",
        )
    ax.set_xticks(range(counts.shape[1]), list(counts.columns))
    ax.set_yticks(range(len(counts)), [str(c) for c in counts.index])
    ax.set(xlabel="stratum", ylabel="client")
    alpha = "IID" if manifest.alpha is None else f"α={manifest.alpha:g}"
    ax.set_title(f"{manifest.num_clients} clients, {alpha}, seed {manifest.seed}", fontsize=9)
    fig.colorbar(image, ax=ax, label="scenes")
    fig.tight_layout()
    return fig
