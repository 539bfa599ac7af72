"""Run the `fltp` entry point in-process and catch how it ends (for the one-line error tests)."""

from __future__ import annotations

import io
import sys

import pytest

from fltp_flower.cli import main


def failing_cli(argv: list[str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> tuple[int, list[str]]:
    """(exit code, stderr lines) of `fltp ARGV`, which must end with SystemExit."""
    monkeypatch.setattr(sys, "argv", ["fltp", *argv])
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))
    with pytest.raises(SystemExit) as ended:
        main()
    return ended.value.code, capsys.readouterr().err.strip().splitlines()
