"""The one error type for bad input files."""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """A file that cannot be read as what it claims to be; the message names the file and the problem."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
