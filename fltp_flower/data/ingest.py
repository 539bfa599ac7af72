"""Bulk reading of scene files with a report: every file is either a Scene or a (path, problem) failure.

Failures are `DataError`s (bad content) and `OSError`s (unreadable file); any other exception is a bug in a
reader and propagates. With `workers > 1` the files are read in a process pool, so `read` must be picklable
(a module-level function or a `functools.partial` of one); results keep the order of `paths` either way.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from fltp_flower.data.errors import DataError
from fltp_flower.data.scene import Scene

SceneReader = Callable[[Path], Scene]
_SUMMARY_FAILURES = 20  # failures listed by `summary()`; the rest are counted


@dataclass
class IngestReport:
    """Scenes read (in input order) and one (path, problem) per file that could not be read."""

    scenes: list[Scene] = field(default_factory=list)
    failures: list[tuple[str, str]] = field(default_factory=list)

    @property
    def num_files(self) -> int:
        return len(self.scenes) + len(self.failures)

    def summary(self) -> str:
        """One line of counts, then one line per failure (at most 20 listed)."""
        lines = [f"read {len(self.scenes)} of {self.num_files} file(s); {len(self.failures)} failed"]
        lines += [f"  {path}: {problem}" for path, problem in self.failures[:_SUMMARY_FAILURES]]
        if len(self.failures) > _SUMMARY_FAILURES:
            lines.append(f"  ... and {len(self.failures) - _SUMMARY_FAILURES} more")
        return "\n".join(lines)

    def raise_if_strict(self, strict: bool) -> None:
        """Raise a DataError listing the failures when `strict` and any file failed."""
        if strict and self.failures:
            where = self.failures[0][0] if len(self.failures) == 1 else f"{len(self.failures)} files"
            raise DataError(where, self.summary())


def _read_one(read: SceneReader, path: Path) -> Scene | tuple[str, str]:
    try:
        return read(path)
    except DataError as exc:  # the error may name another file (e.g. a map): keep both
        return (str(path), exc.problem if exc.path == str(path) else f"{exc.path}: {exc.problem}")
    except OSError as exc:
        return (str(path), f"cannot read file: {exc.strerror or exc}")


def ingest(paths: Iterable[str | Path], read: SceneReader, workers: int = 1, progress: bool = False,
           chunksize: int = 16) -> IngestReport:
    """Read every path with `read`; return the scenes and the failures (nothing is skipped silently)."""
    files = [Path(p) for p in paths]
    report = IngestReport()
    bar = tqdm(total=len(files), desc="ingest", unit="file", disable=not progress)
    try:
        if workers <= 1 or len(files) <= 1:
            results: Iterable[Scene | tuple[str, str]] = (_read_one(read, p) for p in files)
            _collect(report, results, bar)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                _collect(report, pool.map(_read_one, [read] * len(files), files, chunksize=chunksize), bar)
    finally:
        bar.close()
    return report


def _collect(report: IngestReport, results: Iterable[Scene | tuple[str, str]], bar: tqdm) -> None:
    for result in results:
        if isinstance(result, Scene):
            report.scenes.append(result)
        else:
            report.failures.append(result)
        bar.update(1)
