"""Per-client partition statistics: sizes and stratum histograms (the heatmap is `viz.partition`)."""

from __future__ import annotations

import pandas as pd

from fltp_flower.data.manifest import Manifest
from fltp_flower.data.partition import STRATA, labels_by_id


def client_strata(manifest: Manifest, meta: pd.DataFrame) -> pd.DataFrame:
    """Rows = client ids; columns: city, size, and the count of scenes per stratum E/M/H."""
    stratum_of = labels_by_id(meta)
    rows = []
    for cid in sorted(manifest.clients):
        counts = stratum_of.reindex(manifest.clients[cid]).value_counts()
        rows.append({"client": cid, "city": manifest.client_city.get(cid, ""), "size": len(manifest.clients[cid]),
                     **{s: int(counts.get(s, 0)) for s in STRATA}})
    return pd.DataFrame(rows, columns=["client", "city", "size", *STRATA]).set_index("client")
