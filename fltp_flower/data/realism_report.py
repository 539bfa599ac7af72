"""The realism report (`fltp data realism`): the measures of `realism` per city of a source beside real
Argoverse v1.1 sequences, as a table (Markdown, JSON) and histograms.

API: `realism_table(groups)` (the table as a DataFrame of formatted cells), `sequence_files(folder)` and
`subsample_by_city(files, n)` (which CSVs are read), `realism_report(...)` (the command's numbers and files).
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
import pandas as pd

from fltp_flower.data.errors import DataError
from fltp_flower.data.realism import DT, MANOEUVRES, SG_ORDER, SG_WINDOW, collect, measure, summarise
from fltp_flower.data.scene import NUM_STEPS, Scene

REAL_LABEL = "real v1.1"
LEGEND = (f"Smoothing: scipy.signal.savgol_filter, window {SG_WINDOW} steps ({SG_WINDOW * DT:.1f} s), polyorder "
          f"{SG_ORDER}, per axis, on contiguous valid runs of >= {SG_WINDOW} steps; shares are fractions of 1; "
          "percentiles are over scenes unless the row says otherwise.")


# (row label, measure keys shown in its cell, separated by " / ")
TABLE_ROWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("scenes", ("scenes",)),
    ("focal valid at all 50 steps (share)", ("focal_complete",)),
    ("focal jitter, m (p50 / p90)", ("focal_jitter_p50", "focal_jitter_p90")),
    ("OTHERS jitter, m (p50 over tracks)", ("others_jitter_p50",)),
    ("AV jitter, m (p50)", ("av_jitter_p50",)),
    ("focal standing still 5 s (share)", ("focal_still",)),
    ("focal nearly stationary, mean speed < 1 m/s (share)", ("focal_nearly_stationary",)),
    ("focal mean speed, m/s (p10 / p50 / p90)", ("focal_mean_speed_p10", "focal_mean_speed_p50",
                                                 "focal_mean_speed_p90")),
    ("focal acceleration magnitude, m/s² (p50 / p90)", ("focal_acc_p50", "focal_acc_p90")),
    ("focal abs. heading change over 5 s, deg (p50 / p90)", ("focal_heading_p50", "focal_heading_p90")),
    ("future manoeuvre (left / right / straight / stationary)", tuple(f"manoeuvre_{m}" for m in MANOEUVRES)),
    ("constant-velocity ADE / FDE, m (mean)", ("cv_ade", "cv_fde")),
    ("λ: track ids per scene (p50 / p90)", ("tracks_p50", "tracks_p90")),
    ("OTHERS tracks per scene (p50)", ("others_tracks_p50",)),
    ("interaction: moving tracks < 2 m for 0.3 s (share of scenes)", ("interaction",)),
    ("apparent overlap: vehicles < 1.5 m for 0.3 s (share of scenes)", ("overlap",)),
    ("static OTHERS, >= 10 steps (share of tracks)", ("others_static",)),
    ("OTHERS max distance to AV, m (p50 / p90)", ("others_max_dist_av_p50", "others_max_dist_av_p90")),
    ("OTHERS fragments, < 50 steps (share of tracks)", ("fragment_share",)),
    ("fragment length, steps (p50 over fragments)", ("fragment_length_p50",)),
    ("OTHERS tracks with a gap (share)", ("gap_share",)),
    ("timestamp step std, ms (p50)", ("timestamp_std_ms_p50",)),
    ("held positions, focal / OTHERS (share of steps)", ("focal_held", "others_held")),
)


def format_number(x: float) -> str:
    """2–3 significant digits ("–" for NaN, whole numbers from 100 up)."""
    if x is None or math.isnan(x):
        return "–"
    if x == 0 or abs(x) >= 100:
        return f"{x:.0f}"
    return f"{x:.3g}"


def format_table(numbers: Mapping[str, Mapping[str, float]]) -> pd.DataFrame:
    """Rows `TABLE_ROWS` × one column per group of `numbers` ({group: summarise(...)}), formatted cells."""
    cells = {g: [" / ".join(format_number(m.get(k, math.nan)) for k in keys) for _, keys in TABLE_ROWS]
             for g, m in numbers.items()}
    return pd.DataFrame(cells, index=pd.Index([label for label, _ in TABLE_ROWS], name="measure"))


def realism_table(groups: Mapping[str, Sequence[Scene]]) -> pd.DataFrame:
    """The realism table of scene groups ({column name: scenes})."""
    return format_table({g: measure(s) for g, s in groups.items()})


def to_markdown(table: pd.DataFrame) -> str:
    """A DataFrame of strings as a Markdown table (index as the first column)."""
    head = [table.index.name or "", *map(str, table.columns)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([" --- "] * len(head)) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in (i, *row)) + " |"
              for i, row in zip(table.index, table.to_numpy())]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- figures
# file stem -> (samples key, x label, integer bins)
FIGURES: dict[str, tuple[str, str, bool]] = {
    "hist_focal_mean_speed": ("focal_mean_speed", "focal mean speed (m/s)", False),
    "hist_focal_jitter": ("focal_jitter", "focal jitter (m, per-axis RMS of raw − smoothed)", False),
    "hist_others_jitter": ("others_jitter", "OTHERS jitter (m, per track)", False),
    "hist_others_max_dist_av": ("others_max_dist_av", "OTHERS max distance to the AV per scene (m)", False),
    "hist_fragment_length": ("fragment_length", "OTHERS fragment length (valid steps)", True),
    "hist_focal_acceleration": ("focal_acc", "focal |acceleration|, median over steps (m/s²)", False),
    "hist_focal_heading_change": ("focal_heading", "focal |heading change| over 5 s (deg)", False),
}


def _figure_values(samples: Mapping[str, np.ndarray], key: str) -> np.ndarray:
    if not samples:
        return np.zeros(0)
    if key == "fragment_length":
        steps = samples["others_valid_steps"]
        return steps[steps < NUM_STEPS]
    x = samples[key]
    return x[np.isfinite(x)]


def histogram_figure(values: Mapping[str, np.ndarray], xlabel: str, integer: bool = False):
    """Overlaid density histograms (one step outline per group; the real data dashed black), common bins
    over the pooled 0.5–99.5 % range (values outside are clipped into the end bins)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.2), layout="constrained")
    ax = fig.add_subplot()
    pooled = np.concatenate([v for v in values.values()]) if values else np.zeros(0)
    if pooled.size == 0:
        ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
    else:
        if integer:
            bins = np.arange(0.5, NUM_STEPS + 0.5)
            lo, hi = bins[0], bins[-1]
        else:
            lo, hi = np.percentile(pooled, [0.5, 99.5])
            hi = hi if hi > lo else lo + 1.0
            bins = np.linspace(lo, hi, int(np.clip(np.sqrt(pooled.size), 10, 40)) + 1)
        for name, v in values.items():
            if v.size == 0:
                continue
            real = name == REAL_LABEL
            ax.hist(np.clip(v, lo, hi), bins=bins, density=True, histtype="step", linewidth=1.6,
                    linestyle="--" if real else "-", color="black" if real else None, label=f"{name} (n={v.size})")
        ax.legend(fontsize=8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density")
    ax.grid(alpha=0.3)
    return fig


# --------------------------------------------------------------------------------------------- sources
def default_against() -> Path:
    """The real v1.1 sample CSVs: `../shared/data/argoverse/forecasting_sample/data` beside the repo root."""
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "argoverse" / "forecasting_sample" / "data"


def _sorted_csvs(folder: Path) -> list[Path]:
    files = list(folder.glob("*.csv"))
    return sorted(files, key=lambda f: int(f.stem)) if all(f.stem.isdigit() for f in files) else sorted(files)


def sequence_files(folder: Path, split: str = "all") -> list[Path]:
    """The sequence CSVs of an Argoverse root (`<folder>/{train,val}/data`, train then val for "all") or of a
    folder holding them directly (`split` then does not apply), in sorted file order."""
    if split not in ("train", "val", "all"):
        raise ValueError(f"split must be train, val or all, got {split!r}")
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(folder, "no such folder")
    if any((folder / s / "data").is_dir() for s in ("train", "val")):
        splits = ("train", "val") if split == "all" else (split,)
        missing = [s for s in splits if not (folder / s / "data").is_dir()]
        if split != "all" and missing:
            raise DataError(folder / split / "data", "no such split folder")
        files = [f for s in splits if s not in missing for f in _sorted_csvs(folder / s / "data")]
    else:
        files = _sorted_csvs(folder)
    if not files:
        raise DataError(folder, "no sequence CSVs (expected <folder>/*.csv or <folder>/{train,val}/data/*.csv)")
    return files



def _peek_city(path: Path) -> str:
    """CITY_NAME of the first data row ("?" when the file does not show one; it is read, and reported, later)."""
    try:
        with open(path, encoding="utf-8") as handle:
            header = handle.readline().strip().split(",")
            return handle.readline().strip().split(",")[header.index("CITY_NAME")]
    except (OSError, UnicodeDecodeError, ValueError, IndexError):
        return "?"


def subsample_by_city(files: Sequence[Path], max_per_city: int) -> list[Path]:
    """At most `max_per_city` files per city (city of the first data row), evenly spaced in the given order."""
    by_city: dict[str, list[Path]] = {}
    for f in files:
        by_city.setdefault(_peek_city(f), []).append(f)
    keep = set()
    for group in by_city.values():
        n, k = len(group), min(len(group), max(max_per_city, 0))
        keep.update(group[i] for i in np.arange(k) * n // max(k, 1))
    return [f for f in files if f in keep]


def read_scenes(files: Iterable[Path]) -> tuple[list[Scene], list[tuple[str, str]]]:
    """Scenes of the readable files (no maps) and (path, problem) of the others."""
    from fltp_flower.data.argoverse_v1 import read_sequence_csv

    scenes, bad = [], []
    for f in files:
        try:
            scenes.append(read_sequence_csv(f))
        except DataError as exc:
            bad.append((str(f), exc.problem))
    return scenes, bad


def by_city(scenes: Iterable[Scene]) -> dict[str, list[Scene]]:
    """Scenes grouped by city, cities in sorted order."""
    groups: dict[str, list[Scene]] = {}
    for s in scenes:
        groups.setdefault(s.city, []).append(s)
    return dict(sorted(groups.items()))


# --------------------------------------------------------------------------------------------- command
@dataclass
class RealismReport:
    """What `fltp data realism` computed: measures and samples per column, bad files per input."""

    numbers: dict[str, dict[str, float]]
    samples: dict[str, dict[str, np.ndarray]]
    bad_files: dict[str, list[tuple[str, str]]]
    inputs: dict[str, str]
    seconds: float = 0.0
    settings: dict[str, object] = field(default_factory=dict)

    @property
    def table(self) -> pd.DataFrame:
        return format_table(self.numbers)

    def markdown(self) -> str:
        return to_markdown(self.table) + "\n\n" + LEGEND + "\n"

    def to_json(self) -> str:
        clean = {g: {k: (None if math.isnan(v) else v) for k, v in m.items()} for g, m in self.numbers.items()}
        return json.dumps({"inputs": self.inputs, "settings": self.settings, "columns": list(self.numbers),
                           "measures": clean, "bad_files": {k: [{"path": p, "problem": why} for p, why in v]
                                                            for k, v in self.bad_files.items()},
                           "smoothing": {"filter": "scipy.signal.savgol_filter", "window_steps": SG_WINDOW,
                                         "polyorder": SG_ORDER, "min_run_steps": SG_WINDOW},
                           "seconds": round(self.seconds, 2)}, indent=1) + "\n"

    def write(self, out: Path) -> list[Path]:
        """realism.md, realism.json and the histogram PNGs in `out`, each written atomically."""
        from fltp_flower.data.files import atomic_path, atomic_write_text

        out = Path(out)
        written = [out / "realism.md", out / "realism.json"]
        atomic_write_text(written[0], self.markdown())
        atomic_write_text(written[1], self.to_json())
        for stem, (key, label, integer) in FIGURES.items():
            fig = histogram_figure({g: _figure_values(s, key) for g, s in self.samples.items()}, label, integer)
            path = out / f"{stem}.png"
            with atomic_path(path, suffix=".png") as tmp:
                fig.savefig(tmp, format="png", dpi=110)
            written.append(path)
        return written


def folder_of(source: str) -> Path:
    """SOURCE as a folder (the default `resolve` of `realism_report`)."""
    return Path(source).expanduser().resolve()


def realism_report(source: str, against: str | Path | None = None, split: str = "all", max_scenes: int = 600,
                   log: TextIO | None = None, resolve: Callable[[str], Path] = folder_of) -> RealismReport:
    """Measures of SOURCE (one column per city) and of `against` (one column, `REAL_LABEL`; None: skipped).
    `resolve` gives SOURCE's folder (the CLI passes `corpus.resolve_source`, which also takes and generates
    "synthetic:<preset>[:<seed>]").

    Bad files are skipped and listed on `log` (count and names; default: stderr at call time)."""
    log = log or sys.stderr
    start = time.perf_counter()
    inputs: dict[str, tuple[str, Path]] = {"source": (source, resolve(source))}
    if against is not None:
        inputs["against"] = (str(against), Path(against).expanduser().resolve())
    numbers: dict[str, dict[str, float]] = {}
    samples: dict[str, dict[str, np.ndarray]] = {}
    bad_files: dict[str, list[tuple[str, str]]] = {}
    for role, (name, folder) in inputs.items():
        files = subsample_by_city(sequence_files(folder, split), max_scenes)
        scenes, bad = read_scenes(files)
        bad_files[role] = bad
        if bad:
            print(f"{name}: skipped {len(bad)} bad file(s) of {len(files)}:", file=log)
            for path, why in bad:
                print(f"  {path}: {why}", file=log)
        if not scenes:
            raise DataError(folder, f"no readable sequence CSV ({len(bad)} bad file(s))")
        groups = by_city(scenes) if role == "source" else {REAL_LABEL: scenes}
        for column, group in groups.items():
            label = column if column not in numbers else f"{column} ({role})"
            samples[label] = collect(group)
            numbers[label] = summarise(samples[label])
    return RealismReport(numbers, samples, bad_files, {k: str(v[1]) for k, v in inputs.items()},
                         time.perf_counter() - start, {"split": split, "max_scenes_per_city": max_scenes})
