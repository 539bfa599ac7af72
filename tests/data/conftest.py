"""Shared fixtures for the reader tests: real sample-data folders and a small hand-made sequence CSV."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from support.sample_data import AV2_DIR, SAMPLE_CSVS

from fltp_flower.data.scene import NUM_STEPS, Scene

ARGOVERSE_CSV_DIR = SAMPLE_CSVS
AV2_SCENARIO_DIR = AV2_DIR / "forecasting_scenarios" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
CSV_HEADER = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"


@pytest.fixture(scope="session")
def argoverse_csvs() -> list[Path]:
    files = sorted(ARGOVERSE_CSV_DIR.glob("*.csv"))
    if not files:
        pytest.skip(f"real Argoverse sample CSVs absent ({ARGOVERSE_CSV_DIR})")
    return files


@pytest.fixture(scope="session")
def av2_scenario_dir() -> Path:
    if not AV2_SCENARIO_DIR.is_dir():
        pytest.skip(f"real AV2 scenario absent ({AV2_SCENARIO_DIR})")
    return AV2_SCENARIO_DIR


@pytest.fixture(scope="session")
def av2_extra_maps() -> list[Path]:
    files = sorted((AV2_DIR / "extra_log_maps").glob("*/log_map_archive_*.json"))
    if not files:
        pytest.skip(f"extra AV2 log maps absent ({AV2_DIR / 'extra_log_maps'})")
    return files


def _small_csv_rows(start: float = 100.0) -> list[list[str]]:
    """Rows (as strings) of a valid sequence: AV and AGENT on all 50 steps, OTHERS "o1" on steps 10..14."""
    rows = []
    for t in range(NUM_STEPS):
        stamp = f"{start + 0.1 * t:.6f}"
        rows.append([stamp, "av", "AV", f"{1.0 * t:.6f}", "0.000000", "PIT"])
        rows.append([stamp, "ag", "AGENT", f"{2.0 * t:.6f}", "5.000000", "PIT"])
        if 10 <= t < 15:
            rows.append([stamp, "o1", "OTHERS", "-3.000000", f"{0.5 * t:.6f}", "PIT"])
    return rows


def _write_rows(path: Path, rows: list[list[str]], header: str = CSV_HEADER) -> Path:
    path.write_text(header + "\n" + "".join(",".join(r) + "\n" for r in rows))
    return path


def _make_scene(positions: np.ndarray, valid: np.ndarray, city: str = "PIT") -> Scene:
    """A Scene with tracks "t0".."t{N-1}": t0 is the AGENT, t1 the AV, the rest OTHERS."""
    n = positions.shape[0]
    types = np.array(["AGENT", "AV"] + ["OTHERS"] * (n - 2), dtype=str)
    return Scene(seq_id="hand", city=city, timestamps=1000.0 + 0.1 * np.arange(NUM_STEPS),
                 track_ids=np.array([f"t{i}" for i in range(n)], dtype=str), object_types=types,
                 positions=np.where(valid[..., None], positions, 0.0), valid=valid, agent_index=0, av_index=1)


@pytest.fixture
def small_rows() -> list[list[str]]:
    """Fresh rows of the hand-made valid sequence (see `_small_csv_rows`), safe to mutate."""
    return _small_csv_rows()


@pytest.fixture
def write_csv():
    """`write_csv(path, rows, header=CSV_HEADER) -> path`: write string rows as a CSV."""
    return _write_rows


@pytest.fixture
def scene_factory():
    """`scene_factory(positions (N,50,2), valid (N,50), city="PIT") -> Scene` (t0 AGENT, t1 AV)."""
    return _make_scene
