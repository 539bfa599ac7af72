"""Samples for training: read + featurise scene files (optionally through the FeatureCache), Dataset, DataLoader.

`prepare_samples` turns Argoverse v1 CSV paths (read with `read_sequence_csv` and the city's vector map from
`map_dir`) or in-memory Scenes into feature samples (default `hivt_sample`); `make_loader` batches them with
a seeded generator (same seed -> same order).
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset

from fltp_flower.data.cache import FeatureCache, Sample, source_identity
from fltp_flower.data.errors import DataError
from fltp_flower.data.hivt_features import FEATURE_VERSION, collate_hivt, hivt_sample
from fltp_flower.data.scene import Scene

Featurize = Callable[[Scene], Sample]


class SceneDataset(Dataset):
    """A map-style dataset over preprocessed samples (a list, or any sequence of sample dicts)."""

    def __init__(self, samples: Sequence[Sample]) -> None:
        self.samples = samples

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> Sample:
        return self.samples[index]


def make_loader(samples: Sequence[Sample] | Dataset, batch_size: int, shuffle: bool, seed: int = 0,
                collate: Callable[[list[Sample]], Any] = collate_hivt, num_workers: int = 0,
                drop_last: bool = False) -> DataLoader:
    """A DataLoader whose shuffling comes from `torch.Generator().manual_seed(seed)`."""
    dataset = samples if isinstance(samples, Dataset) else SceneDataset(samples)
    generator = torch.Generator().manual_seed(int(seed))
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, collate_fn=collate,
                      num_workers=num_workers, generator=generator, drop_last=drop_last)


# ------------------------------------------------------------------------------------------- reading
_CITY_MAPS: dict[str, dict] = {}  # map_dir -> {city: VectorMap}, loaded once per process


def _city_maps(map_dir: str) -> dict:
    if map_dir not in _CITY_MAPS:
        from fltp_flower.data.argoverse_v1 import load_city_maps

        _CITY_MAPS[map_dir] = load_city_maps(map_dir)
    return _CITY_MAPS[map_dir]


def _csv_city(path: Path) -> str | None:
    """CITY_NAME of the first data row (None if the file does not look like a sequence CSV)."""
    try:
        with open(path, encoding="utf-8") as handle:
            header = handle.readline().strip().split(",")
            row = handle.readline().strip().split(",")
        return row[header.index("CITY_NAME")]
    except (OSError, UnicodeDecodeError, ValueError, IndexError):
        return None


def read_scene(path: str | Path, map_dir: str | None = None, lane_margin: float = 100.0) -> Scene:
    """Read one v1 CSV; with `map_dir`, attach the lanes of its city's vector map (DataError if none)."""
    from fltp_flower.data.argoverse_v1 import read_sequence_csv

    path = Path(path)
    if map_dir is None:
        return read_sequence_csv(path)
    maps = _city_maps(map_dir)
    city = _csv_city(path)
    if city not in maps:
        city = read_sequence_csv(path).city  # raises the precise DataError for a malformed file
        if city not in maps:
            raise DataError(path, f"no vector map for city {city!r} in {map_dir} (have {sorted(maps)})")
    return read_sequence_csv(path, maps[city], lane_margin=lane_margin)


def load_features(path: str | Path, featurize: Featurize = hivt_sample, map_dir: str | None = None,
                  lane_margin: float = 100.0) -> Sample:
    """read_scene + featurize: the loader `prepare_samples` runs per file (picklable via partial)."""
    scene = read_scene(path, map_dir, lane_margin)
    try:
        return featurize(scene)
    except DataError:
        raise
    except (ValueError, IndexError) as exc:
        raise DataError(path, f"cannot featurise scene: {exc}") from exc


def _describe(featurize: Featurize) -> str:
    if isinstance(featurize, functools.partial):
        kw = ",".join(f"{k}={v!r}" for k, v in sorted(featurize.keywords.items()))
        return f"{_describe(featurize.func)}({','.join(map(repr, featurize.args))};{kw})"
    return f"{featurize.__module__}.{featurize.__qualname__}"


def loader_params(featurize: Featurize = hivt_sample, map_dir: str | Path | None = None,
                  lane_margin: float = 100.0) -> dict[str, Any]:
    """Cache params describing what `load_features` computes (featurizer, margin, map file identities)."""
    maps: dict[str, str] = {}
    if map_dir is not None:
        from fltp_flower.data.argoverse_v1 import find_map_files

        maps = {city: source_identity(p) for city, p in find_map_files(map_dir).items()}
    return {"featurize": _describe(featurize), "lane_margin": float(lane_margin), "maps": maps}


def feature_cache(root: str | Path, featurize: Featurize = hivt_sample, map_dir: str | Path | None = None,
                  lane_margin: float = 100.0, kind: str = "hivt", version: str = FEATURE_VERSION,
                  shard_size: int = 256) -> FeatureCache:
    """The FeatureCache whose params match `prepare_samples(..., featurize, map_dir, lane_margin)`."""
    return FeatureCache(root, kind, version, loader_params(featurize, map_dir, lane_margin), shard_size)


def prepare_samples(sources: Sequence[str | Path | Scene], *, map_dir: str | Path | None = None,
                    featurize: Featurize = hivt_sample, lane_margin: float = 100.0,
                    cache: FeatureCache | None = None, workers: int = 0, progress: bool = False,
                    strict: bool = True) -> list[Sample]:
    """Samples of `sources` in order: Scenes are featurised in memory; paths are read (+ map) and featurised,
    through `cache` when given (built where missing or stale). A bad file raises DataError when `strict`;
    otherwise it is left out with a warning naming it."""
    md = None if map_dir is None else os.fspath(map_dir)
    paths = [Path(s) for s in sources if not isinstance(s, Scene)]
    loaders = {p: functools.partial(load_features, p, featurize, md, lane_margin) for p in paths}
    by_path: dict[Path, Sample] = {}
    failures: list[tuple[str, str]] = []
    if cache is not None and paths:
        expected = loader_params(featurize, md, lane_margin)
        if cache.params != expected:
            raise ValueError(f"cache params {cache.params} do not match this preparation {expected}; "
                             "build the cache with dataset.feature_cache(...)")
        failures = cache.build(list(loaders.items()), workers=workers, progress=progress, skip_errors=not strict)
        bad = {f[0] for f in failures}
        ok = [p for p in dict.fromkeys(paths) if os.fspath(p) not in bad]
        by_path = dict(zip(ok, cache.get(ok)))
    elif paths:
        by_path, failures = _load_in_memory(loaders, workers, strict)
    for source, problem in failures:
        warnings.warn(f"left out {source}: {problem}", stacklevel=2)
    return [featurize(s) if isinstance(s, Scene) else by_path[Path(s)] for s in sources
            if isinstance(s, Scene) or Path(s) in by_path]


def _try(loader: Callable[[], Sample]) -> Sample | str:
    try:
        return loader()
    except DataError as exc:
        return exc.problem
    except OSError as exc:
        return str(exc)


def _load_in_memory(loaders: dict[Path, Callable[[], Sample]], workers: int, strict: bool
                    ) -> tuple[dict[Path, Sample], list[tuple[str, str]]]:
    run = loaders.values() if strict else [functools.partial(_try, f) for f in loaders.values()]
    if workers > 1 and len(loaders) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            results = list(pool.map(_call, run, chunksize=max(1, len(loaders) // (4 * workers))))
    else:
        results = [f() for f in run]
    out, failures = {}, []
    for path, result in zip(loaders, results):
        if isinstance(result, str):
            failures.append((os.fspath(path), result))
        else:
            out[path] = result
    return out, failures


def _call(loader: Callable[[], Any]) -> Any:
    return loader()
