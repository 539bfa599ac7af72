"""The one error type for bad input files."""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """A file that cannot be read as what it claims to be; the message names the file and the problem."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


def check_magic(path: str | Path, magic: bytes, what: str) -> Path:
    """`path` as a Path, after checking that it is a readable, non-empty file starting with `magic`;
    DataError naming the file otherwise (`what`, with its article: e.g. "an MCAP round log")."""
    path = Path(path)
    if path.exists() and not path.is_file():
        raise DataError(path, f"not a file, cannot be {what}")
    try:
        with path.open("rb") as handle:
            head = handle.read(len(magic))
    except OSError as exc:
        raise DataError(path, f"cannot read {what} ({exc.strerror or exc})") from None
    if not head:
        raise DataError(path, f"empty file, not {what}")
    if head != magic:
        raise DataError(path, f"not {what} (wrong magic bytes)")
    return path
