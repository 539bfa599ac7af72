"""Atomic writes and the advisory lock: no partial file on error, usual permissions, exclusive lock."""

from __future__ import annotations

import multiprocessing
import os
import stat
import time
from pathlib import Path

import pytest

from fltp_flower.data.files import atomic_path, atomic_write, atomic_write_text, file_lock


def _folder_entries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_atomic_write_text_replaces_and_leaves_no_temp_file(tmp_path: Path) -> None:
    target = tmp_path / "a.json"
    atomic_write_text(target, "old")
    atomic_write_text(target, "new ü")
    assert target.read_text(encoding="utf-8") == "new ü"
    assert _folder_entries(tmp_path) == ["a.json"]


def test_failed_write_keeps_the_old_file_and_removes_the_temp(tmp_path: Path) -> None:
    target = tmp_path / "a.bin"
    atomic_write(target, lambda h: h.write(b"complete"))

    def half_then_crash(handle) -> None:
        handle.write(b"half")
        raise RuntimeError("writer died")

    with pytest.raises(RuntimeError, match="writer died"):
        atomic_write(target, half_then_crash)
    assert target.read_bytes() == b"complete"
    assert _folder_entries(tmp_path) == ["a.bin"]


def test_atomic_path_gives_a_plain_open_s_permissions(tmp_path: Path) -> None:
    umask = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "table.parquet", suffix=".parquet") as tmp:
            assert tmp.endswith(".parquet") and Path(tmp).parent == tmp_path
            Path(tmp).write_text("x")
    finally:
        os.umask(umask)
    mode = stat.S_IMODE((tmp_path / "table.parquet").stat().st_mode)
    assert mode == 0o644


def _hold_lock(path: str, ready, seconds: float) -> None:
    with file_lock(Path(path)):
        ready.set()
        time.sleep(seconds)


def test_file_lock_is_exclusive_across_processes(tmp_path: Path) -> None:
    lock = tmp_path / "x.lock"
    ctx = multiprocessing.get_context("spawn")
    ready = ctx.Event()
    holder = ctx.Process(target=_hold_lock, args=(str(lock), ready, 1.5))
    holder.start()
    try:
        assert ready.wait(30)
        start = time.monotonic()
        with file_lock(lock):
            waited = time.monotonic() - start
    finally:
        holder.join(30)
    assert waited > 0.5, f"the lock was taken while another process held it (waited {waited:.2f} s)"


def _try_lock(path: str, out: multiprocessing.Queue) -> None:
    try:
        with file_lock(Path(path), blocking=False):
            out.put("got")
    except BlockingIOError:
        out.put("busy")


def test_file_lock_without_blocking_refuses_at_once_while_another_process_holds_it(tmp_path: Path) -> None:
    lock = tmp_path / "job.lock"
    out: multiprocessing.Queue = multiprocessing.Queue()
    with file_lock(lock, blocking=False):
        other = multiprocessing.Process(target=_try_lock, args=(str(lock), out))
        other.start()
        other.join(30)
        assert out.get(timeout=5) == "busy"
    other = multiprocessing.Process(target=_try_lock, args=(str(lock), out))
    other.start()
    other.join(30)
    assert out.get(timeout=5) == "got"
