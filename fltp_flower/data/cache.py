"""On-disk cache of preprocessed samples (dicts of numpy arrays / scalars / strings), sharded and keyed.

Layout: `<root>/<kind>/v<version>-<config digest>/` holding `config.json`, `.lock` and `shards/`, where each
shard is `<name>.pkl` (a pickled list of up to `shard_size` samples) plus `<name>.json` (its manifest: item
keys and sources, in shard order). The manifest is written only after its shard is complete, and both go
through a temp file + `os.replace`, so a shard that was half-written (crash, kill) is never listed or read.

Item key = sha256 of (kind, version, params, source identity); source identity = absolute path + size +
mtime_ns of the source file (cheap: a stat, not a read of 200k CSVs). Any change of version, params or the
source file (a rewrite, `touch`) changes the key, so the old entry is never found again and is rebuilt. Not
detected: an edit that keeps both size and mtime_ns (only possible by resetting mtime deliberately).
Builds take an exclusive `fcntl.flock` on `.lock`, so concurrent builders of one cache do the work once;
readers take no lock (shards are immutable once listed).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from contextlib import AbstractContextManager
from pathlib import Path
from typing import IO, Any

from tqdm import tqdm

from fltp_flower.data.errors import DataError
from fltp_flower.data.files import atomic_write, file_lock

Sample = dict[str, Any]
Source = str | os.PathLike
Loader = Callable[[], Sample]


def _dump_samples(samples: list[Sample], handle: IO[bytes]) -> None:
    pickle.dump(samples, handle, protocol=pickle.HIGHEST_PROTOCOL)


def source_identity(source: Source) -> str:
    """`<absolute path>|<size>|<mtime_ns>` of a source file; DataError if it cannot be stat'ed."""
    path = os.path.abspath(os.fspath(source))
    try:
        st = os.stat(path)
    except OSError as exc:
        raise DataError(path, f"cannot stat cache source: {exc.strerror or exc}") from None
    return f"{path}|{st.st_size}|{st.st_mtime_ns}"


def _canonical(obj: Any) -> str:
    def default(o: Any) -> Any:
        if isinstance(o, os.PathLike):
            return os.fspath(o)
        raise TypeError(f"cache params must be JSON values (or paths), got {type(o).__name__}")
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=default)


def _build_shard(shard_dir: str, entries: list[tuple[str, str, Loader]], skip_errors: bool
                 ) -> tuple[int, list[tuple[str, str]]]:
    """Run the loaders of one chunk, write its shard then its manifest. Returns (#stored, failures)."""
    samples, keys, sources, failures = [], [], [], []
    for key, source, loader in entries:
        try:
            samples.append(loader())
        except (DataError, OSError) as exc:
            if not skip_errors:
                raise
            failures.append((source, exc.problem if isinstance(exc, DataError) else str(exc)))
            continue
        keys.append(key)
        sources.append(source)
    if samples:
        name = hashlib.sha256("".join(keys).encode()).hexdigest()[:24]
        folder = Path(shard_dir)
        atomic_write(folder / f"{name}.pkl", lambda f: _dump_samples(samples, f))
        manifest = json.dumps({"keys": keys, "sources": sources}).encode()
        atomic_write(folder / f"{name}.json", lambda f: f.write(manifest))
    return len(samples), failures


class FeatureCache:
    """Sharded on-disk cache of samples keyed by (kind, version, params, source file identity)."""

    def __init__(self, root: str | os.PathLike, kind: str, version: str, params: dict[str, Any],
                 shard_size: int = 256) -> None:
        self.kind, self.version, self.params = kind, str(version), dict(params)
        self.shard_size = int(shard_size)
        self._config = _canonical({"kind": kind, "version": self.version, "params": self.params})
        digest = hashlib.sha256(self._config.encode()).hexdigest()[:16]
        self.directory = Path(root) / kind / f"v{self.version}-{digest}"
        self.shard_dir = self.directory / "shards"
        self._index: dict[str, tuple[str, int]] = {}  # key -> (shard name, position)
        self._seen: set[str] = set()  # manifests already read

    # ------------------------------------------------------------------ keys and index
    def key(self, source: Source) -> str:
        """The item key of `source` now (changes when the file, version or params change)."""
        return hashlib.sha256(f"{self._config}\n{source_identity(source)}".encode()).hexdigest()

    def _refresh(self) -> None:
        if not self.shard_dir.is_dir():
            return
        for manifest in sorted(self.shard_dir.glob("*.json")):
            if manifest.name in self._seen:
                continue
            try:
                keys = json.loads(manifest.read_text())["keys"]
            except (OSError, ValueError, KeyError) as exc:
                raise DataError(manifest, f"unreadable cache manifest ({exc}); delete it to rebuild") from None
            if manifest.with_suffix(".pkl").exists():
                self._index.update({k: (manifest.stem, i) for i, k in enumerate(keys)})
                self._seen.add(manifest.name)

    def missing(self, sources: Iterable[Source]) -> list[Source]:
        """The sources with no valid entry (never built, or stale)."""
        self._refresh()
        return [s for s in sources if self.key(s) not in self._index]

    def __contains__(self, source: Source) -> bool:
        return not self.missing([source])

    # ------------------------------------------------------------------ build
    def _locked(self) -> AbstractContextManager[None]:
        self.shard_dir.mkdir(parents=True, exist_ok=True)
        return file_lock(self.directory / ".lock")

    def build(self, items: Sequence[tuple[Source, Loader]], workers: int = 0, progress: bool = False,
              skip_errors: bool = False) -> list[tuple[str, str]]:
        """Build the missing/stale items in chunks of `shard_size` (a process pool when `workers` > 1).

        `loader()` returns the sample of its source; with `workers` > 1 it must be picklable (a module-level
        function or a `functools.partial`). A DataError/OSError from a loader propagates (chunks already
        written stay valid) unless `skip_errors`, which returns the failures as (source, message) instead.
        """
        with self._locked():
            if not (self.directory / "config.json").exists():
                atomic_write(self.directory / "config.json", lambda f: f.write(self._config.encode()))
            self._refresh()
            todo: dict[str, tuple[str, Loader]] = {}
            for source, loader in items:
                key = self.key(source)
                if key not in self._index:
                    todo.setdefault(key, (os.fspath(source), loader))
            self._drop_superseded({src: k for k, (src, _) in todo.items()})
            entries = [(k, src, loader) for k, (src, loader) in todo.items()]
            failures = self._run(entries, workers, progress, skip_errors)
            self._refresh()
        return failures

    def _run(self, entries: list[tuple[str, str, Loader]], workers: int, progress: bool, skip: bool
             ) -> list[tuple[str, str]]:
        if not entries:
            return []
        size = self.shard_size if workers <= 1 else max(1, min(self.shard_size, math.ceil(len(entries) / workers)))
        chunks = [entries[i : i + size] for i in range(0, len(entries), size)]
        failures: list[tuple[str, str]] = []
        with tqdm(total=len(entries), desc=f"cache {self.kind}", unit="scene", disable=not progress) as bar:
            if workers <= 1 or len(chunks) == 1:
                for chunk in chunks:
                    failures += _build_shard(str(self.shard_dir), chunk, skip)[1]
                    bar.update(len(chunk))
                return failures
            with ProcessPoolExecutor(max_workers=workers) as pool:
                pending = {pool.submit(_build_shard, str(self.shard_dir), c, skip): len(c) for c in chunks}
                while pending:
                    done, _ = wait(pending, return_when=FIRST_EXCEPTION)
                    for future in done:
                        if future.exception() is not None:
                            for other in pending:
                                other.cancel()
                            raise future.exception()  # type: ignore[misc]
                        failures += future.result()[1]
                        bar.update(pending.pop(future))
        return failures

    def _drop_superseded(self, current: dict[str, str]) -> None:
        """Delete shards all of whose entries are stale versions of sources being rebuilt now."""
        for manifest in sorted(self.shard_dir.glob("*.json")):
            data = json.loads(manifest.read_text())
            if data["sources"] and all(src in current and current[src] != k
                                       for k, src in zip(data["keys"], data["sources"])):
                manifest.unlink()
                manifest.with_suffix(".pkl").unlink(missing_ok=True)
                for k in data["keys"]:
                    self._index.pop(k, None)
                self._seen.discard(manifest.name)

    # ------------------------------------------------------------------ read
    def get(self, ids: Sequence[Source]) -> list[Sample]:
        """The samples of `ids` (sources), in order; KeyError naming the first missing or stale one."""
        self._refresh()
        where = []
        for source in ids:
            key = self.key(source)
            if key not in self._index:
                raise KeyError(f"{os.fspath(source)}: not in cache {self.directory} (never built, or stale)")
            where.append(self._index[key])
        shards = {name: self._load(name) for name in sorted({name for name, _ in where})}
        return [shards[name][pos] for name, pos in where]

    def _load(self, name: str) -> list[Sample]:
        path = self.shard_dir / f"{name}.pkl"
        try:
            with open(path, "rb") as handle:
                return pickle.load(handle)
        except FileNotFoundError:
            raise KeyError(f"{path}: cache shard removed by a concurrent rebuild") from None
        except (pickle.UnpicklingError, EOFError, ValueError) as exc:
            raise DataError(path, f"unreadable cache shard ({exc}); delete it to rebuild") from None
