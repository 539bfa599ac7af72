"""Which scenes a ClientApp owns, loaded once per process and run.

Simulation: `node_config = {"partition-id": i, "num-partitions": C}` -> client i of the manifest built from
the run config (the same one the ServerApp builds). Deployment: `--node-config` gives either
`partition-id` (+ `num-partitions`, optionally `manifest="<path>"`) or `data-dir="<Argoverse-format root>"`
with `client-id=<int>` for a vehicle's own scenes (its `train` split is its training data).
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from fltp_flower.config import RunConfig
from fltp_flower.corpus import Corpus, cached_corpus, ensure_manifest, metadata, open_corpus, samples
from fltp_flower.data.complexity import FEATURE_NAMES, TRAIN_SPLIT
from fltp_flower.data.errors import DataError
from fltp_flower.data.manifest import read_manifest
from fltp_flower.models.registry import ModelFamily, model_family


@dataclass
class ClientData:
    """A client's training samples and the raw complexity features (S, 4) of its scenes."""

    client_id: int
    city: str
    samples: list[dict]
    features: np.ndarray
    family: ModelFamily


_LOADED: OrderedDict[tuple, ClientData] = OrderedDict()
# The clients a process keeps in memory, least recently used dropped first. A SuperNode serves one vehicle; a
# simulation actor serves a different client in nearly every message, so an unbounded cache grows with C (at
# C = 50 five actors held 1-2.5 GB each and Ray's memory monitor killed ClientApps). Reloading goes through the
# on-disk feature cache.
CACHED_CLIENTS = 2


def _raw_features(corpus: Corpus, seq_ids: list[str]) -> tuple[np.ndarray, str]:
    """(S', 4) raw features [t, v, d, λ] of the train scenes among `seq_ids` and their city, from the corpus's
    metadata table (built once, scenes read once; unreadable scenes are left out and listed in its report)."""
    meta = metadata(corpus)
    train = meta[meta["split"] == TRAIN_SPLIT].set_index("seq_id")
    rows = train.loc[train.index.intersection(pd.Index(seq_ids))]
    return rows[list(FEATURE_NAMES)].to_numpy(np.float64), (str(rows["city"].iloc[0]) if len(rows) else "")


def load_client_data(node_config: dict[str, Any], cfg: RunConfig, run_id: int = 0) -> ClientData:
    """The ClientData of this node, cached in this process by run, node config and data settings. A warm process
    (Ray actor, deploy/warm_clientapp.py) keeps the last `CACHED_CLIENTS` clients from message to message; a new
    run drops the others' data."""
    key = (run_id, tuple(sorted(node_config.items())), cfg.data, cfg.manifest, cfg.alpha, cfg.seed, cfg.val_size,
           cfg.model, cfg.mixture, cfg.mixture_size)
    if key in _LOADED:
        _LOADED.move_to_end(key)
        return _LOADED[key]
    for old in [k for k in _LOADED if k[0] != run_id]:
        del _LOADED[old]
    family = model_family(cfg.model)
    if "data-dir" in node_config:
        corpus = open_corpus(str(node_config["data-dir"]))
        cid = int(node_config.get("client-id", node_config.get("partition-id", 0)))
        paths = corpus.split_files("train")
        if not paths:
            raise DataError(corpus.root / "train" / "data", "no scene files in this client's data directory")
        seq_ids = [p.stem for p in paths]
    else:
        if "partition-id" not in node_config:
            raise ValueError("node config needs partition-id (simulation/manifest) or data-dir (own data)")
        cid = int(node_config["partition-id"])
        if cfg.manifest:
            manifest = read_manifest(cfg.manifest)
            corpus = open_corpus(manifest.source.root)
        else:
            corpus = cached_corpus(cfg.data)
            manifest = ensure_manifest(corpus, int(node_config["num-partitions"]), cfg.alpha, cfg.seed, cfg.val_size,
                                       cfg.mixture_tuple(), cfg.mixture_scenes())
        if cid not in manifest.clients:
            raise ValueError(f"partition {cid} is not in the manifest (clients 0..{manifest.num_clients - 1})")
        seq_ids = list(manifest.clients[cid])
    features, city = _raw_features(corpus, seq_ids)
    data = ClientData(client_id=cid, city=city, samples=samples(corpus, family, seq_ids, TRAIN_SPLIT),
                      features=features, family=family)
    if not data.samples or not len(features):
        raise DataError(corpus.root, f"client {cid} has no usable scenes")
    _LOADED[key] = data
    while len(_LOADED) > CACHED_CLIENTS:
        _LOADED.popitem(last=False)
    return data


def limit_threads() -> int:
    """Limit torch to the CPUs this ClientApp was given (Ray's assignment, else OMP_NUM_THREADS, else 1)."""
    import torch

    n = 0
    try:
        import ray

        if ray.is_initialized():
            n = int(ray.get_runtime_context().get_assigned_resources().get("CPU", 0))
    except Exception:  # noqa: BLE001 - not inside a Ray actor
        n = 0
    n = n or int(os.environ.get("OMP_NUM_THREADS", "0") or 0) or 1
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n

