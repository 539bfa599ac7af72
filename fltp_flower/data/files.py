"""File helpers every writer shares: an exclusive advisory lock and atomic writes."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO


@contextmanager
def file_lock(path: Path, blocking: bool = True) -> Iterator[None]:
    """Hold an exclusive advisory lock on `path` for the body (POSIX flock; no locking where fcntl is missing).
    With `blocking=False`, BlockingIOError at once when another process holds it."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a+b") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _read_umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


_UMASK = _read_umask()  # read once: os.umask can only be read by setting it, process-wide


def usual_permissions(path: str | Path) -> None:
    """Give a mkstemp file (0600) the permissions a plain `open` would (0666 minus the umask)."""
    os.chmod(path, 0o666 & ~_UMASK)


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[str]:
    """Yield a temp file name in `path`'s folder; on success it replaces `path`, on error it is removed.

    For writers that want a file name (parquet, savefig, Rerun); `suffix` keeps their format detection happy.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        usual_permissions(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], None], fsync: bool = True) -> None:
    """Write `path` through a temp file in the same folder (fsync'd unless told not to), then `os.replace`;
    no partial file on error."""
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        write(handle)
        handle.flush()
        if fsync:
            os.fsync(handle.fileno())


def atomic_write_text(path: str | Path, text: str, fsync: bool = False) -> None:
    """Write `text` (UTF-8, newlines as given) to `path` atomically. No fsync by default: bulk writers (the
    synthetic city's CSVs) mark completion with a last file of their own."""
    atomic_write(path, lambda handle: handle.write(text.encode("utf-8")), fsync=fsync)
