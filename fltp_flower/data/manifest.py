"""The partition manifest (SPEC §6): written once, read by simulation and deployment alike.

JSON layout (version 1): {"version", "source": {"root", "kind", "preset", "seed"}, "seed", "alpha",
"num_clients", "min_size", "mixture": null | [p_H, p_M, p_E], "mixture_size": null | scenes (optional),
"clients": {"<id>": [seq ids]},
"client_city": {"<id>": city}, "validation": {"E": [...], "M": [...], "H": [...]},
"norm": {"fmin", "fmax", "s"}, "rank_edges": [10 floats]}.

The norm constants and rank edges are those of the whole training split (they define the strata the
mixture draws from). Without a mixture the clients cover the training split, so the federated
min/max protocol of SPEC §5 reproduces exactly these constants.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from fltp_flower.data.complexity import NUM_BINS, TRAIN_SPLIT, NormConstants, corpus_constants
from fltp_flower.data.errors import DataError
from fltp_flower.data.files import atomic_write_text
from fltp_flower.data.partition import (
    STRATA,
    apply_mixture,
    client_cities,
    derive_seed,
    partition_clients,
    validation_set,
)

MANIFEST_VERSION = 1
SOURCE_KINDS = ("argoverse-v1", "av2", "synthetic")
_TAG_BUILD_MIXTURE, _TAG_BUILD_PARTITION, _TAG_BUILD_VALIDATION = 11, 12, 13


@dataclass(frozen=True)
class DataSource:
    """Where the scenes come from: a root folder, its kind, and the synthetic preset/seed if any."""

    root: str
    kind: str
    preset: str | None = None
    seed: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in SOURCE_KINDS:
            raise ValueError(f"data source kind {self.kind!r} is not one of {SOURCE_KINDS}")


@dataclass(eq=False)
class Manifest:
    """A federation's data layout: clients' seq ids, their cities, the validation set, and the constants."""

    source: DataSource
    seed: int
    alpha: float | None
    num_clients: int
    clients: dict[int, list[str]]
    client_city: dict[int, str]
    validation: dict[str, list[str]]
    norm: NormConstants
    rank_edges: np.ndarray
    mixture: tuple[float, float, float] | None = None
    mixture_size: int | None = None  # scenes the mixture drew when fixed; None: the largest its shares allow
    min_size: int = 2
    version: int = MANIFEST_VERSION
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": self.version,
            "source": {
                "root": self.source.root,
                "kind": self.source.kind,
                "preset": self.source.preset,
                "seed": self.source.seed,
            },
            "seed": self.seed,
            "alpha": self.alpha,
            "num_clients": self.num_clients,
            "min_size": self.min_size,
            "mixture": None if self.mixture is None else list(self.mixture),
            "mixture_size": self.mixture_size,
            "clients": {str(c): list(ids) for c, ids in sorted(self.clients.items())},
            "client_city": {str(c): city for c, city in sorted(self.client_city.items())},
            "validation": {s: list(self.validation[s]) for s in STRATA},
            "norm": self.norm.to_dict(),
            "rank_edges": np.asarray(self.rank_edges, float).tolist(),
            "extra": self.extra,
        }

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Manifest) and self.to_dict() == other.to_dict()

    @property
    def train_ids(self) -> list[str]:
        """Every training seq id, client by client."""
        return [s for c in sorted(self.clients) for s in self.clients[c]]

    @property
    def validation_ids(self) -> list[str]:
        return [s for stratum in STRATA for s in self.validation[stratum]]


def write_manifest(manifest: Manifest, path: str | Path) -> None:
    """Write the manifest as JSON, atomically (temp file in the same folder, then os.replace)."""
    atomic_write_text(path, json.dumps(manifest.to_dict(), indent=1))


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _id_lists(path: Path, data: object, name: str) -> dict[str, list[str]]:
    if not isinstance(data, dict) or not all(
        isinstance(v, list) and all(isinstance(s, str) for s in v) for v in data.values()
    ):
        raise DataError(path, f"{name!r} must map keys to lists of seq-id strings")
    return data


def _client_keys(path: Path, data: dict, name: str) -> dict[int, Any]:
    try:
        out = {int(k): v for k, v in data.items()}
    except ValueError as exc:
        raise DataError(path, f"{name!r} has a non-integer client id ({exc})") from exc
    return out


def manifest_from_dict(data: Any, path: str | Path = "<manifest>") -> Manifest:
    """Validate a decoded manifest; DataError naming `path` and the first problem found."""
    path = Path(path)
    required = (
        "version",
        "source",
        "seed",
        "alpha",
        "num_clients",
        "min_size",
        "mixture",
        "clients",
        "client_city",
        "validation",
        "norm",
        "rank_edges",
    )
    if not isinstance(data, dict):
        raise DataError(path, "manifest is not a JSON object")
    missing = [k for k in required if k not in data]
    if missing:
        raise DataError(path, f"manifest lacks keys {missing}")
    if data["version"] != MANIFEST_VERSION:
        raise DataError(
            path, f"unsupported manifest version {data['version']!r} (expected {MANIFEST_VERSION})"
        )
    for key in ("seed", "num_clients", "min_size"):
        if not _is_int(data[key]):
            raise DataError(path, f"{key!r} must be an integer, got {data[key]!r}")
    if data["alpha"] is not None and not (_is_num(data["alpha"]) and data["alpha"] > 0):
        raise DataError(path, f"'alpha' must be null or a positive number, got {data['alpha']!r}")
    mixture = data["mixture"]
    if mixture is not None and not (
        isinstance(mixture, list) and len(mixture) == 3 and all(map(_is_num, mixture))
    ):
        raise DataError(path, f"'mixture' must be null or [p_H, p_M, p_E], got {mixture!r}")
    mixture_size = data.get("mixture_size")  # absent in manifests written before the key existed
    if mixture_size is not None and not (_is_int(mixture_size) and mixture_size > 0 and mixture is not None):
        raise DataError(path, f"'mixture_size' must be null or a positive integer with a 'mixture', "
                              f"got {mixture_size!r}")
    src = data["source"]
    try:
        if not isinstance(src, dict) or not isinstance(src.get("root"), str):
            raise TypeError("'source' must hold a string 'root'")
        if src.get("seed") is not None and not _is_int(src["seed"]):
            raise ValueError("'source.seed' must be null or an integer")
        if src.get("preset") is not None and not isinstance(src["preset"], str):
            raise ValueError("'source.preset' must be null or a string")
        source = DataSource(src["root"], src.get("kind"), src.get("preset"), src.get("seed"))
        norm = NormConstants.from_dict(data["norm"])
    except (ValueError, TypeError) as exc:
        raise DataError(path, str(exc)) from exc
    edges = data["rank_edges"]
    if (
        not (isinstance(edges, list) and len(edges) == NUM_BINS and all(map(_is_num, edges)))
        or (np.diff(np.asarray(edges, float)) < 0).any()
    ):
        raise DataError(path, f"'rank_edges' must be {NUM_BINS} ascending numbers")
    clients = _client_keys(path, _id_lists(path, data["clients"], "clients"), "clients")
    if sorted(clients) != list(range(data["num_clients"])):
        raise DataError(path, f"client ids {sorted(clients)} are not 0..{data['num_clients'] - 1}")
    city = data["client_city"]
    if not isinstance(city, dict) or not all(isinstance(v, str) for v in city.values()):
        raise DataError(path, "'client_city' must map client ids to city names")
    city = _client_keys(path, city, "client_city")
    if set(city) != set(clients):
        raise DataError(path, "'client_city' does not name the same clients as 'clients'")
    validation = _id_lists(path, data["validation"], "validation")
    if set(validation) != set(STRATA):
        raise DataError(path, f"'validation' must have exactly the keys {list(STRATA)}")
    seen: dict[str, set[str]] = {"train": set(), "val": set()}  # ids are unique within a split only
    for split, owner, ids in [
        *(("train", f"client {c}", v) for c, v in sorted(clients.items())),
        *(("val", f"validation {s}", validation[s]) for s in STRATA),
    ]:
        overlap = seen[split].intersection(ids)
        if overlap or len(set(ids)) != len(ids):
            raise DataError(
                path, f"{owner} repeats seq ids held elsewhere, e.g. {sorted(overlap or ids)[:3]}"
            )
        seen[split].update(ids)
    extra = data.get("extra", {})
    if not isinstance(extra, dict):
        raise DataError(path, "'extra' must be an object")
    return Manifest(
        source=source,
        seed=data["seed"],
        alpha=None if data["alpha"] is None else float(data["alpha"]),
        num_clients=data["num_clients"],
        clients=clients,
        client_city=city,
        validation={s: validation[s] for s in STRATA},
        norm=norm,
        rank_edges=np.asarray(edges, float),
        mixture=None if mixture is None else tuple(float(p) for p in mixture),
        mixture_size=mixture_size,
        min_size=data["min_size"],
        extra=extra,
    )


def read_manifest(path: str | Path) -> Manifest:
    """Read and validate a manifest; DataError on unreadable JSON, missing keys, wrong types or overlaps."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(path, f"cannot read manifest JSON ({exc})") from exc
    return manifest_from_dict(data, path)


def run_validation(meta: pd.DataFrame, val_size: int, seed: int) -> dict[str, list[str]]:
    """Stratum (E, M, H) -> sorted seq ids of the fixed mixed validation set of a run with this `seed`.

    The one draw behind a manifest's validation (`build_manifest`) and `fltp train-central`/`fltp evaluate`
    without a manifest, so the centralized rows are scored on exactly the federated runs' scenes. It depends
    on the 'val' rows of `meta`, `val_size` and `seed` only (not on alpha, the clients or a mixture).
    """
    val = validation_set(meta, val_size, derive_seed(seed, _TAG_BUILD_VALIDATION))
    return {s: sorted(val.loc[val["stratum"] == s, "seq_id"].tolist()) for s in STRATA}


def build_manifest(
    meta: pd.DataFrame,
    num_clients: int,
    alpha: float | None,
    seed: int,
    val_size: int,
    mixture: tuple[float, float, float] | None = None,
    min_size: int = 2,
    *,
    source: DataSource,
    mixture_size: int | None = None,
) -> Manifest:
    """Partition a metadata table (all splits) into a manifest.

    Steps: constants/edges from the 'train' rows; optional Mix(p_H, p_M, p_E) of the train rows (`mixture_size`
    scenes, or the largest the strata allow when None); client
    partition of what remains; mixed validation set from the 'val' rows (`run_validation`). Sub-seeds derive
    from `seed`.
    """
    norm, edges = corpus_constants(meta)
    train = meta[meta["split"] == TRAIN_SPLIT]
    if mixture is not None:
        train = apply_mixture(train, *mixture, seed=derive_seed(seed, _TAG_BUILD_MIXTURE), size=mixture_size)
    elif mixture_size is not None:
        raise ValueError(f"mixture_size={mixture_size} needs a mixture")
    clients = partition_clients(train, num_clients, alpha, derive_seed(seed, _TAG_BUILD_PARTITION), min_size)
    return Manifest(
        source=source,
        seed=seed,
        alpha=alpha,
        num_clients=num_clients,
        clients=clients,
        client_city=client_cities(train, clients),
        validation=run_validation(meta, val_size, seed),
        norm=norm,
        rank_edges=edges,
        mixture=None if mixture is None else tuple(map(float, mixture)),
        mixture_size=mixture_size,
        min_size=min_size,
    )
