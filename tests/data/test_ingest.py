"""Bulk ingest: bad files are reported (never silently skipped), order is kept, strict mode raises."""

from __future__ import annotations

from pathlib import Path

import pytest

from fltp_flower.data.argoverse_v1 import read_sequence_csv
from fltp_flower.data.errors import DataError
from fltp_flower.data.ingest import IngestReport, ingest


@pytest.fixture
def mixed_files(tmp_path: Path, small_rows, write_csv) -> list[Path]:
    """good 1, bad (no AV) 2, good 3, missing file 4, bad (empty) 5."""
    good1 = write_csv(tmp_path / "1.csv", small_rows)
    no_av = write_csv(tmp_path / "2.csv", [r for r in small_rows if r[2] != "AV"])
    good3 = write_csv(tmp_path / "3.csv", small_rows)
    empty = tmp_path / "5.csv"
    empty.write_text("")
    return [good1, no_av, good3, tmp_path / "4.csv", empty]


def test_ingest_reports_every_failure_in_order(mixed_files: list[Path]) -> None:
    report = ingest(mixed_files, read_sequence_csv)
    assert [s.seq_id for s in report.scenes] == ["1", "3"]
    assert [Path(p).name for p, _ in report.failures] == ["2.csv", "4.csv", "5.csv"]
    problems = {Path(p).name: problem for p, problem in report.failures}
    assert "no AV" in problems["2.csv"] and "cannot read" in problems["4.csv"] and "empty" in problems["5.csv"]
    assert report.num_files == 5
    summary = report.summary()
    assert summary.splitlines()[0] == "read 2 of 5 file(s); 3 failed"
    assert all(str(p) in summary for p in mixed_files[1::2] + [mixed_files[3]])


def test_strict_raises_with_the_failures_and_lenient_does_not(mixed_files: list[Path]) -> None:
    report = ingest(mixed_files, read_sequence_csv)
    report.raise_if_strict(False)
    with pytest.raises(DataError) as info:
        report.raise_if_strict(True)
    assert "3 files" in str(info.value) and "2.csv" in str(info.value) and "no AV" in str(info.value)
    single = ingest(mixed_files[:2], read_sequence_csv)
    with pytest.raises(DataError) as info:
        single.raise_if_strict(True)
    assert info.value.path == str(mixed_files[1])
    ingest(mixed_files[:1], read_sequence_csv).raise_if_strict(True)  # no failure: no raise


def test_implausible_tracks_are_skipped_and_reported(tmp_path: Path, small_rows, write_csv) -> None:
    far = [r[:3] + ["2000000.0"] + r[4:] if r[1] == "o1" and r[0] == "101.200000" else r for r in small_rows]
    jump = [r[:3] + ["204.0"] + r[4:] if r[1] == "ag" and r[0] == "100.300000" else r for r in small_rows]
    files = [write_csv(tmp_path / "1.csv", small_rows), write_csv(tmp_path / "2.csv", far),
             write_csv(tmp_path / "3.csv", jump)]
    report = ingest(files, read_sequence_csv)
    assert [s.seq_id for s in report.scenes] == ["1"]
    problems = dict(report.failures)
    assert problems[str(files[1])].startswith("track o1: coordinate (2000000.0, 6.0)")
    assert problems[str(files[2])].startswith("track ag: moves 200.00 m in 0.1000 s")
    summary = report.summary()
    assert summary.splitlines()[0] == "read 1 of 3 file(s); 2 failed"
    assert f"{files[1]}: track o1: coordinate" in summary and f"{files[2]}: track ag: moves" in summary


def test_summary_truncates_long_failure_lists() -> None:
    report = IngestReport(failures=[(f"f{i}.csv", "bad") for i in range(25)])
    lines = report.summary().splitlines()
    assert lines[0] == "read 0 of 25 file(s); 25 failed" and len(lines) == 22 and lines[-1].endswith("5 more")


def test_errors_naming_another_file_keep_both_names(tmp_path: Path) -> None:
    def read(path: Path):
        raise DataError(tmp_path / "map.xml", "bad map")

    report = ingest([tmp_path / "a.csv"], read)
    assert report.failures == [(str(tmp_path / "a.csv"), f"{tmp_path / 'map.xml'}: bad map")]


def test_reader_bugs_propagate(tmp_path: Path) -> None:
    def read(path: Path):
        raise RuntimeError("bug")

    with pytest.raises(RuntimeError):
        ingest([tmp_path / "a.csv"], read)


def test_parallel_ingest_matches_serial(mixed_files: list[Path]) -> None:
    serial = ingest(mixed_files, read_sequence_csv)
    parallel = ingest(mixed_files, read_sequence_csv, workers=2, chunksize=1)
    assert [s.seq_id for s in parallel.scenes] == [s.seq_id for s in serial.scenes]
    assert parallel.failures == serial.failures
