"""A data source end to end: the dataset root, its per-scene metadata, partition manifests, feature samples and
the train / validation ids of a centralized run (`central_data`, shared by the CLI and the viewer).

`open_corpus("synthetic:default")` generates the built-in city on first use; any other string is an
Argoverse-format root (`<root>/{train,val}/data/*.csv`, optional `<root>/map_files/*.xml`). Derived files
(metadata parquet, manifests, feature cache) live in a work folder under `data_home()`, never next to the data,
and are built once under a file lock so that concurrent ClientApps share them safely. The work folder is keyed
by the data (synthetic.json's bytes, or the split folders' mtimes) and by `COMPLEXITY_VERSION`, so a change of
the complexity rule gets fresh metadata, manifests and strata.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from fltp_flower.config import data_home
from fltp_flower.data import complexity
from fltp_flower.data.complexity import StaleMetadataError, read_metadata, score_corpus, write_metadata
from fltp_flower.data.dataset import feature_cache, prepare_samples, read_scene
from fltp_flower.data.errors import DataError
from fltp_flower.data.files import atomic_write_text, file_lock
from fltp_flower.data.manifest import (
    DataSource,
    Manifest,
    build_manifest,
    read_manifest,
    run_validation,
    write_manifest,
)
from fltp_flower.data.partition import STRATA
from fltp_flower.models.registry import ModelFamily

BUILTIN = "synthetic:"
SPLITS = ("train", "val")


class ClientChoiceError(ValueError):
    """`central_data` was asked for a client it cannot take (no manifest, or not one of its clients)."""


@dataclass(frozen=True)
class Corpus:
    """A dataset root and where its derived files go."""

    root: Path
    source: DataSource
    work: Path

    @property
    def map_dir(self) -> Path | None:
        d = self.root / "map_files"
        return d if d.is_dir() and any(d.glob("*_vector_map.xml")) else None

    def scene_path(self, seq_id: str, split: str) -> Path:
        return self.root / split / "data" / f"{seq_id}.csv"

    def split_files(self, split: str) -> list[Path]:
        from fltp_flower.data.argoverse_v1 import iter_sequence_files

        folder = self.root / split / "data"
        return iter_sequence_files(self.root, split) if folder.is_dir() else []


def _version_tag() -> bytes:
    """What of the code keys a work folder besides the data: the complexity rule's version (metadata,
    manifests and strata derive from it), so files built under another rule are never reused."""
    return f"|complexity-v{complexity.COMPLEXITY_VERSION}".encode()


def open_corpus(data: str, progress: bool = False) -> Corpus:
    """The corpus named by a run config's `data` value ("synthetic:<preset>[:<seed>]" or a directory)."""
    if data.startswith(BUILTIN):
        from fltp_flower.data.synthetic import generate_dataset, get_preset

        preset, _, seed_text = data[len(BUILTIN):].partition(":")
        get_preset(preset)  # clear error for an unknown preset
        seed = int(seed_text or 0)
        root = data_home() / f"synthetic-{preset}-seed{seed}"
        generate_dataset(root, preset, seed=seed, progress=progress)  # reuses a complete one; locked inside
        identity = (root / "synthetic.json").read_bytes()  # a regenerated dataset gets a fresh work folder
        work = root / "fltp" / hashlib.sha1(identity + _version_tag()).hexdigest()[:10]
        return Corpus(root, DataSource(str(root), "synthetic", preset, seed), work)
    root = Path(data).expanduser().resolve()
    if not (root / "train" / "data").is_dir():
        raise DataError(root, "not an Argoverse-format dataset root (expected <root>/train/data/*.csv)")
    # The split folders' mtimes change when files are added or removed: derived files are then rebuilt.
    stamps = [str(root)] + [str((root / s / "data").stat().st_mtime_ns) for s in SPLITS if (root / s / "data").is_dir()]
    digest = hashlib.sha1("|".join(stamps).encode() + _version_tag()).hexdigest()[:10]
    return Corpus(root, DataSource(str(root), "argoverse-v1"), data_home() / "work" / f"{root.name}-{digest}")


def resolve_source(source: str) -> Path:
    """The folder of a SOURCE: "synthetic:<preset>[:<seed>]" (generated on first use) or a folder."""
    if source.startswith("synthetic:"):
        return open_corpus(source, progress=True).root
    return Path(source).expanduser().resolve()


def _scenes(corpus: Corpus, failures: list[tuple[str, str]]) -> Iterator:
    md = None if corpus.map_dir is None else str(corpus.map_dir)
    for split in SPLITS:
        for path in corpus.split_files(split):
            try:
                yield read_scene(path, md)
            except DataError as exc:
                failures.append((str(path), exc.problem))


def metadata(corpus: Corpus, strict: bool = False) -> pd.DataFrame:
    """The per-scene metadata table (features, κ, ρ, stratum), built once. Bad files are skipped and listed
    in `<work>/ingest-report.txt` (DataError instead when `strict`)."""
    path = corpus.work / "metadata.parquet"
    with file_lock(corpus.work / ".metadata.lock"):
        if path.exists():
            try:
                return read_metadata(path)
            except StaleMetadataError:  # built under another complexity rule: rebuilt below, then replaced
                pass
        failures: list[tuple[str, str]] = []
        report = corpus.work / "ingest-report.txt"
        try:
            # the split is the file's `<split>/data/` folder (not its seq id: train and val reuse ids)
            meta = score_corpus(_scenes(corpus, failures), lambda s: Path(s.source).parent.parent.name)
        except ValueError as exc:  # no usable train scene at all
            raise DataError(corpus.root, f"{exc} ({len(failures)} bad file(s), listed in {report})") from None
        finally:
            atomic_write_text(report, "".join(f"{p}: {why}\n" for p, why in failures) or "no bad files\n")
        if failures and strict:
            raise DataError(corpus.root, f"{len(failures)} bad file(s); see {report}")
        write_metadata(meta, path)
        return meta


def manifest_path(corpus: Corpus, num_clients: int, alpha: float, seed: int, val_size: int,
                  mixture: tuple[float, float, float] | None = None, mixture_size: int | None = None,
                  min_size: int = 2) -> Path:
    """Where the manifest of these settings is kept (`ensure_manifest` builds with min_size 2)."""
    tag = "iid" if alpha <= 0 else f"a{alpha:g}"
    mix = "" if mixture is None else "-mix" + "-".join(f"{x:g}" for x in mixture)
    mix += "" if mixture_size is None else f"-n{mixture_size}"
    mix += "" if min_size == 2 else f"-m{min_size}"
    return corpus.work / "manifests" / f"c{num_clients}-{tag}-s{seed}-v{val_size}{mix}.json"


def ensure_manifest(corpus: Corpus, num_clients: int, alpha: float, seed: int, val_size: int,
                    mixture: tuple[float, float, float] | None = None, mixture_size: int | None = None
                    ) -> Manifest:
    """The manifest for these settings, partitioned once and then read back (alpha <= 0: IID; `mixture`:
    the clients share a Mix(p_H, p_M, p_E) of the training split, of `mixture_size` scenes or the largest the
    strata allow)."""
    path = manifest_path(corpus, num_clients, alpha, seed, val_size, mixture, mixture_size)
    with file_lock(path.with_suffix(".lock")):
        if not path.exists():
            meta = metadata(corpus)
            manifest = build_manifest(meta, num_clients, None if alpha <= 0 else alpha, seed, val_size,
                                      mixture=mixture, source=corpus.source, mixture_size=mixture_size)
            write_manifest(manifest, path)
    return read_manifest(path)


def samples(corpus: Corpus, family: ModelFamily, seq_ids: Sequence[str], split: str,
            progress: bool = False) -> list[dict]:
    """Feature samples of `seq_ids` (in order) through the on-disk cache; bad files are left out with a
    warning naming them."""
    featurize = family.featurize
    md = corpus.map_dir
    cache = feature_cache(corpus.work / "cache", featurize, md, kind=family.name.split("-")[0],
                          version=family.feature_version)
    paths = [corpus.scene_path(s, split) for s in seq_ids]
    return prepare_samples(paths, map_dir=md, featurize=featurize, cache=cache, progress=progress, strict=False)


def validation_samples(corpus: Corpus, family: ModelFamily, seq_ids: Sequence[str], strata: Sequence[str]
                       ) -> tuple[list[dict], list[str]]:
    """Samples of the validation `seq_ids` (val split) and their strata, a bad file left out of both."""
    got = samples(corpus, family, seq_ids, "val")
    kept = {s["seq_id"] for s in got} if got and "seq_id" in got[0] else set(seq_ids)
    return got, [s for i, s in zip(seq_ids, strata) if i in kept]


def central_data(data: str, manifest: Path | None, client: int | None, val_size: int, seed: int
                 ) -> tuple[Corpus, list[str], list[str], list[str]]:
    """(corpus, train ids, validation ids, their strata): one client's partition of a manifest, or the whole
    training split; the validation set is the manifest's or, without one, the very set a federated run with
    this `seed` and `val_size` validates on (`run_validation`, as in its manifest). ClientChoiceError when
    `client` is given without a manifest or is not one of its clients."""
    if client is not None and manifest is None:
        raise ClientChoiceError("--client needs --manifest (make one with `fltp data partition`)")
    corpus = open_corpus(data, progress=True)
    if manifest is not None:
        m = read_manifest(manifest)
        if client is not None and client not in m.clients:
            raise ClientChoiceError(f"client {client} is not in {manifest} (clients {sorted(m.clients)})")
        train_ids = m.clients[client] if client is not None else m.train_ids
        pairs = [(i, s) for s in STRATA for i in m.validation[s]]
    else:
        meta = metadata(corpus)
        train_ids = meta.loc[meta["split"] == "train", "seq_id"].tolist()
        validation = run_validation(meta, val_size, seed)
        pairs = [(i, s) for s in STRATA for i in validation[s]]
    return corpus, train_ids, [p[0] for p in pairs], [p[1] for p in pairs]


@functools.lru_cache(maxsize=8)
def cached_corpus(data: str) -> Corpus:
    """`open_corpus` once per process (ClientApps in one Ray actor share it)."""
    return open_corpus(data)
