"""Where the real sample data of `../shared/data` lives (tests skip, with the path, where it is absent)."""

from __future__ import annotations

from pathlib import Path

SHARED_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
SAMPLE_CSVS = SHARED_DATA / "argoverse" / "forecasting_sample" / "data"  # Argoverse v1.1 sequence CSVs
AV2_DIR = SHARED_DATA / "av2"
