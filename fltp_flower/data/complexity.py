"""Scene complexity (SPEC §5): raw features [t, v, d, λ], min–max normalisation, κ, ranks ρ and strata.

Shapes: S scenes, T = 50 steps, F = 4 features in the order `FEATURE_NAMES`.

Choices the SPEC leaves open (written down here):
- Features outside the constants' [min, max] (e.g. validation scenes scored with training constants) are
  NOT clipped: their normalised values fall outside [0, s] and κ may leave [0, s]. Ranks are still in
  0..9 because `ranks` sends κ < q_0 to 0 and κ > q_9 to 9.
- A feature with max == min normalises to 0 for every scene; for d that makes (s − d̃) = s, a constant
  offset of s/4 in κ (ranks are unaffected).
- Rank edges q_j, j = 0..9, are the (j+1)·10-th percentiles of the corpus κ (numpy's default linear
  interpolation), so q_9 = max κ; ρ = min{j : κ ≤ q_j} (the paper's 1-based formula minus one).
- The time base of v is the fixed 4.9 s of 49 steps at 10 Hz, not the file's timestamps.
- A focal track that is not valid at all 50 steps is bad input (DataError), as Argoverse guarantees it.
- Left turns t follow the revised rule of SPEC §5 (`COMPLEXITY_VERSION` "2"), read to the letter:
  - θ has 50 entries θ_0..θ_49, one per position. Heading samples come from net displacement: the anchor
    starts at a = p_0; at step i = 1..49 a sample is taken when ‖p_i − a‖ ≥ 1.0 m (≥, not >): θ_i is the
    direction atan2 of p_i − a and the anchor moves to p_i; otherwise θ_i = θ_{i−1}.
  - θ_0 and every step before the first sample take the first sample's heading (back-fill); a track with no
    sample at all (it never gets 1.0 m from p_0) has t = 0.
  - θ is unwrapped over its 50 entries with np.unwrap's default period 2π (steps over π are folded).
  - δ_i = θ_{i+10} − θ_i for i = 0..39; index i is turning when δ_i > 30° (strictly; counter-clockwise is
    positive, so right turns never count).
  - Two turning indices i < j belong to the same turn when j − i ≤ 10 (turning indices 3 and 13 are one
    turn, 3 and 14 are two). The relation chains: a turn is a maximal sequence of turning indices whose
    consecutive gaps are all ≤ 10, and t is the number of such turns.
  - The 1.0 m test is exact floating point (no tolerance): a net displacement that rounds to just under
    1.0 m is not a sample.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from fltp_flower.data.errors import DataError
from fltp_flower.data.files import atomic_path
from fltp_flower.data.scene import NUM_STEPS, Scene

FEATURE_NAMES = ("t", "v", "d", "lambda")
SCALE = 9
NUM_BINS = SCALE + 1
COMPLEXITY_VERSION = "2"  # bump when a feature rule changes: keys the work folder, tags metadata files
HEADING_SAMPLE_M = 1.0  # a heading sample needs this net displacement (≥) from the previous sample's point
TURN_WINDOW = 10  # δ_i = θ_{i+10} − θ_i: a 1 s window at 10 Hz
TURN_MERGE_STEPS = 10  # turning indices at most this many steps apart belong to the same turn
TURN_THRESHOLD_RAD = np.deg2rad(30.0)
TRACK_DURATION_S = (NUM_STEPS - 1) * 0.1
MAX_INTERSECTION_DIST_M = 100.0
STRATUM_OF_RANK = np.array(["E"] * 3 + ["M"] * 4 + ["H"] * 3)
METADATA_COLUMNS = ("seq_id", "city", "split", *FEATURE_NAMES, "kappa", "rank", "stratum", "source")
TRAIN_SPLIT = "train"
METADATA_VERSION_KEY = "fltp.complexity_version"  # parquet key-value metadata of a written metadata table


def _focal_tracks(scenes: Sequence[Scene]) -> np.ndarray:
    """(S, T, 2) focal positions; DataError for a scene whose focal track is not a full, finite 50 steps."""
    tracks = np.empty((len(scenes), NUM_STEPS, 2), np.float64)
    for row, scene in enumerate(scenes):
        where = scene.source or scene.seq_id
        pos = np.asarray(scene.positions)
        if pos.ndim != 3 or pos.shape[1:] != (NUM_STEPS, 2):
            raise DataError(where, f"positions have shape {pos.shape}, expected (N, {NUM_STEPS}, 2)")
        if not 0 <= scene.agent_index < pos.shape[0]:
            raise DataError(where, f"agent_index {scene.agent_index} out of range for {pos.shape[0]} tracks")
        if not np.asarray(scene.valid)[scene.agent_index].all():
            raise DataError(where, "focal track is not valid at all 50 timestamps")
        focal = pos[scene.agent_index]
        if not np.isfinite(focal).all():
            raise DataError(where, "focal track has non-finite positions")
        tracks[row] = focal
    return tracks


def sampled_headings(tracks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((S, T) θ, not unwrapped; (S,) bool has a sample) of (S, T, 2) tracks, from net displacement.

    Anchor a = p_0; at step i ≥ 1 a sample θ_i = atan2(p_i − a) is taken when ‖p_i − a‖ ≥ `HEADING_SAMPLE_M`
    (then a = p_i), else θ_i = θ_{i−1}; θ_0 and the steps before the first sample take its heading. A Python
    loop over the T − 1 steps, vectorised across scenes. A scene without a sample gets θ = 0 throughout.
    """
    tracks = np.asarray(tracks, np.float64)
    num_scenes, num_steps = tracks.shape[:2]
    theta = np.zeros((num_scenes, num_steps))
    anchor = tracks[:, 0].copy()
    current = np.zeros(num_scenes)
    first = np.full(num_scenes, num_steps)  # step of the first sample; num_steps while there is none
    for i in range(1, num_steps):
        offset = tracks[:, i] - anchor
        take = np.hypot(offset[:, 0], offset[:, 1]) >= HEADING_SAMPLE_M
        current = np.where(take, np.arctan2(offset[:, 1], offset[:, 0]), current)
        anchor[take] = tracks[take, i]
        first[take & (first == num_steps)] = i
        theta[:, i] = current
    sampled = first < num_steps
    fill = theta[np.arange(num_scenes), np.minimum(first, num_steps - 1)]  # 0 where there is no sample
    theta = np.where(np.arange(num_steps) < first[:, None], fill[:, None], theta)
    return theta, sampled


def left_turns(tracks: np.ndarray) -> np.ndarray:
    """(S,) int64 number of left turns of (S, T, 2) tracks (SPEC §5, revised rule; see the module notes)."""
    tracks = np.asarray(tracks, np.float64)
    if tracks.shape[1] <= TURN_WINDOW:
        return np.zeros(tracks.shape[0], np.int64)
    theta, sampled = sampled_headings(tracks)
    theta = np.unwrap(theta, axis=1)
    turning = (theta[:, TURN_WINDOW:] - theta[:, :-TURN_WINDOW]) > TURN_THRESHOLD_RAD  # (S, 40): i = 0..39
    index = np.arange(turning.shape[1])
    never = -(TURN_MERGE_STEPS + 1)  # "no earlier turning index": far enough back to start a new turn at 0
    last = np.maximum.accumulate(np.where(turning, index, never), axis=1)
    previous = np.concatenate([np.full((turning.shape[0], 1), never), last[:, :-1]], axis=1)
    starts = turning & (index - previous > TURN_MERGE_STEPS)  # a turning index with none within 10 before it
    return np.where(sampled, starts.sum(axis=1), 0).astype(np.int64)


def mean_speed(tracks: np.ndarray) -> np.ndarray:
    """(S,) float path length / 4.9 s of (S, T, 2) tracks."""
    return np.linalg.norm(np.diff(tracks, axis=1), axis=2).sum(axis=1) / TRACK_DURATION_S


def intersection_distance(track: np.ndarray, scene: Scene) -> float:
    """Mean over the (T, 2) track of min(distance to the nearest intersection-lane centerline point, 100 m)."""
    lanes = scene.lanes
    rows = np.flatnonzero(np.asarray(lanes.is_intersection, bool))
    if rows.size == 0:
        return MAX_INTERSECTION_DIST_M
    points = np.concatenate([np.asarray(lanes.centerlines[i], np.float64).reshape(-1, 2) for i in rows])
    lo = track.min(axis=0) - MAX_INTERSECTION_DIST_M
    hi = track.max(axis=0) + MAX_INTERSECTION_DIST_M
    points = points[((points >= lo) & (points <= hi)).all(axis=1)]
    if points.shape[0] == 0:
        return MAX_INTERSECTION_DIST_M
    nearest = np.empty(track.shape[0])
    for start in range(0, points.shape[0], 20_000):  # chunks bound the (T, M) distance block
        block = np.linalg.norm(track[:, None, :] - points[None, start : start + 20_000, :], axis=2).min(
            axis=1
        )
        nearest = block if start == 0 else np.minimum(nearest, block)
    return float(np.minimum(nearest, MAX_INTERSECTION_DIST_M).mean())


def features_table(scenes: Sequence[Scene]) -> np.ndarray:
    """(S, 4) float64 raw features [t, v, d, λ] of the scenes."""
    scenes = list(scenes)
    tracks = _focal_tracks(scenes)
    table = np.empty((len(scenes), len(FEATURE_NAMES)), np.float64)
    table[:, 0] = left_turns(tracks)
    table[:, 1] = mean_speed(tracks)
    table[:, 2] = [intersection_distance(tracks[i], s) for i, s in enumerate(scenes)]
    table[:, 3] = [np.unique(np.asarray(s.track_ids)).size for s in scenes]
    return table


def scene_features(scene: Scene) -> np.ndarray:
    """(4,) raw features [t, v, d, λ] of one scene."""
    return features_table([scene])[0]


@dataclass(frozen=True, eq=False)
class NormConstants:
    """Min–max normalisation constants: fmin, fmax (4,) per feature of `FEATURE_NAMES`, scale s."""

    fmin: np.ndarray
    fmax: np.ndarray
    s: int = SCALE

    def __post_init__(self) -> None:
        for name in ("fmin", "fmax"):
            value = np.array(getattr(self, name), dtype=np.float64)
            if value.shape != (len(FEATURE_NAMES),) or not np.isfinite(value).all():
                raise ValueError(f"{name} must be 4 finite numbers, got {getattr(self, name)!r}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if (self.fmin > self.fmax).any():
            raise ValueError(f"fmin {self.fmin} exceeds fmax {self.fmax}")
        if isinstance(self.s, bool) or not isinstance(self.s, (int, np.integer)) or self.s < 1:
            raise ValueError(f"s must be a positive integer, got {self.s!r}")
        object.__setattr__(self, "s", int(self.s))

    @classmethod
    def from_features(cls, features: np.ndarray, s: int = SCALE) -> NormConstants:
        """Per-feature min/max of (S, 4) raw features (S >= 1): what one client reports."""
        features = np.asarray(features, np.float64).reshape(-1, len(FEATURE_NAMES))
        if features.shape[0] == 0:
            raise ValueError("cannot take min/max of zero scenes")
        return cls(features.min(axis=0), features.max(axis=0), s)

    @classmethod
    def combine(cls, parts: Sequence[NormConstants]) -> NormConstants:
        """Global constants from per-client ones (the federated protocol of SPEC §5)."""
        if not parts:
            raise ValueError("combine() needs at least one set of constants")
        if len({p.s for p in parts}) != 1:
            raise ValueError(f"cannot combine constants with different scales {sorted({p.s for p in parts})}")
        fmin = np.min([p.fmin for p in parts], axis=0)
        fmax = np.max([p.fmax for p in parts], axis=0)
        return cls(fmin, fmax, parts[0].s)

    def to_dict(self) -> dict:
        return {"fmin": self.fmin.tolist(), "fmax": self.fmax.tolist(), "s": self.s}

    @classmethod
    def from_dict(cls, data: Mapping) -> NormConstants:
        """Inverse of `to_dict`; ValueError on missing keys or wrong values."""
        if not isinstance(data, Mapping) or not {"fmin", "fmax", "s"} <= set(data):
            raise ValueError(f"norm constants need keys fmin, fmax, s; got {data!r}")
        for name in ("fmin", "fmax"):
            values = data[name]
            if not isinstance(values, list) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) for x in values
            ):
                raise ValueError(f"{name} must be a list of numbers, got {values!r}")
        return cls(np.array(data["fmin"], float), np.array(data["fmax"], float), data["s"])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, NormConstants):
            return NotImplemented
        return (
            self.s == other.s
            and np.array_equal(self.fmin, other.fmin)
            and np.array_equal(self.fmax, other.fmax)
        )

    __hash__ = None  # type: ignore[assignment]


def normalise(features: np.ndarray, consts: NormConstants) -> np.ndarray:
    """(S, 4) f̃ = s (f − min)/(max − min), 0 where max == min; not clipped to [0, s]."""
    features = np.asarray(features, np.float64)
    span = consts.fmax - consts.fmin
    safe_span = np.where(span > 0, span, 1.0)
    return np.where(span > 0, consts.s * (features - consts.fmin) / safe_span, 0.0)


def complexity(features: np.ndarray, consts: NormConstants) -> np.ndarray:
    """(S,) κ = ¼ (t̃ + ṽ + (s − d̃) + λ̃) of (S, 4) raw features."""
    scaled = normalise(np.asarray(features, np.float64).reshape(-1, len(FEATURE_NAMES)), consts)
    return 0.25 * (scaled[:, 0] + scaled[:, 1] + (consts.s - scaled[:, 2]) + scaled[:, 3])


def rank_edges(kappa_corpus: np.ndarray, num_bins: int = NUM_BINS) -> np.ndarray:
    """(ℓ,) q_j = the (j+1)·(100/ℓ)-th percentiles of the corpus κ, j = 0..ℓ−1 (q_{ℓ−1} = max κ)."""
    kappa_corpus = np.asarray(kappa_corpus, np.float64).ravel()
    if kappa_corpus.size == 0 or not np.isfinite(kappa_corpus).all():
        raise ValueError("rank edges need a non-empty, finite κ corpus")
    return np.percentile(kappa_corpus, 100.0 * np.arange(1, num_bins + 1) / num_bins)


def ranks(kappa: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(S,) int64 ρ = min{j : κ ≤ q_j}; κ above the last edge gets ℓ − 1."""
    edges = np.asarray(edges, np.float64)
    if edges.ndim != 1 or edges.size == 0 or (np.diff(edges) < 0).any():
        raise ValueError(f"rank edges must be a non-empty ascending vector, got {edges!r}")
    found = np.searchsorted(edges, np.asarray(kappa, np.float64), side="left")
    return np.minimum(found, edges.size - 1).astype(np.int64)


def strata(rank: np.ndarray) -> np.ndarray:
    """(S,) '<U1' stratum per rank: 'E' for 0–2, 'M' for 3–6, 'H' for 7–9."""
    rank = np.asarray(rank)
    if rank.size and (rank.min() < 0 or rank.max() >= NUM_BINS):
        raise ValueError(f"ranks must lie in 0..{NUM_BINS - 1}")
    return STRATUM_OF_RANK[rank.astype(np.int64)]


def corpus_constants(meta: pd.DataFrame) -> tuple[NormConstants, np.ndarray]:
    """(constants, (10,) rank edges) of the training rows of a metadata table (split == 'train')."""
    train = meta[meta["split"] == TRAIN_SPLIT]
    if train.empty:
        raise ValueError("the metadata table has no 'train' rows to take constants from")
    features = train[list(FEATURE_NAMES)].to_numpy(np.float64)
    consts = NormConstants.from_features(features)
    return consts, rank_edges(complexity(features, consts))


def score_corpus(
    scenes: Iterable[Scene],
    split_of: Mapping[str, str] | Callable[[Scene], str],
    chunk_size: int = 1024,
) -> pd.DataFrame:
    """Per-scene metadata table (columns `METADATA_COLUMNS`), scenes streamed in chunks.

    `split_of` maps seq_id -> split (or a scene -> split callable). Constants and rank edges come from the
    'train' rows only and are applied to every split.
    """
    split_for = split_of if callable(split_of) else (lambda scene: split_of[scene.seq_id])
    rows: list[dict] = []
    feature_blocks: list[np.ndarray] = []
    chunk: list[Scene] = []

    def flush() -> None:
        feature_blocks.append(features_table(chunk))
        rows.extend(
            {"seq_id": s.seq_id, "city": s.city, "split": str(split_for(s)), "source": s.source}
            for s in chunk
        )
        chunk.clear()

    for scene in scenes:
        chunk.append(scene)
        if len(chunk) >= chunk_size:
            flush()
    if chunk:
        flush()
    features = np.concatenate(feature_blocks) if feature_blocks else np.zeros((0, len(FEATURE_NAMES)))
    meta = pd.DataFrame(rows, columns=["seq_id", "city", "split", "source"])
    for column, values in zip(FEATURE_NAMES, features.T):
        meta[column] = values
    meta["t"] = meta["t"].astype(np.int64)
    meta["lambda"] = meta["lambda"].astype(np.int64)
    consts, edges = corpus_constants(meta)
    meta["kappa"] = complexity(features, consts)
    meta["rank"] = ranks(meta["kappa"].to_numpy(), edges)
    meta["stratum"] = strata(meta["rank"].to_numpy())
    return meta[list(METADATA_COLUMNS)]


class StaleMetadataError(DataError):
    """A metadata table written under another `COMPLEXITY_VERSION` (or before versions were recorded)."""


def write_metadata(meta: pd.DataFrame, path: str | Path) -> None:
    """Write the metadata table as parquet, atomically (temp file in the same folder, then os.replace), with
    `COMPLEXITY_VERSION` in the file's key-value metadata under `METADATA_VERSION_KEY`."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(meta, preserve_index=False)
    tags = dict(table.schema.metadata or {})
    tags[METADATA_VERSION_KEY.encode()] = COMPLEXITY_VERSION.encode()
    with atomic_path(path, suffix=".parquet") as tmp:
        pq.write_table(table.replace_schema_metadata(tags), tmp)


def metadata_version(path: str | Path) -> str | None:
    """The `COMPLEXITY_VERSION` a metadata parquet was written under (None when it records none);
    DataError when the file is not readable parquet."""
    import pyarrow.parquet as pq

    try:
        tags = pq.read_schema(path).metadata or {}
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise DataError(path, f"not a readable parquet metadata table ({exc})") from exc
    value = tags.get(METADATA_VERSION_KEY.encode())
    return None if value is None else value.decode(errors="replace")


def read_metadata(path: str | Path) -> pd.DataFrame:
    """Read a metadata table; DataError when the file is unreadable or lacks a column of `METADATA_COLUMNS`;
    StaleMetadataError (a DataError) when it was written under another `COMPLEXITY_VERSION` or none."""
    version = metadata_version(path)
    if version != COMPLEXITY_VERSION:
        raise StaleMetadataError(
            path,
            f"metadata table was written under complexity version {version or '(none recorded)'}, "
            f"this code is version {COMPLEXITY_VERSION}: rebuild it (fltp data score)",
        )
    try:
        meta = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise DataError(path, f"not a readable parquet metadata table ({exc})") from exc
    missing = [c for c in METADATA_COLUMNS if c not in meta.columns]
    if missing:
        raise DataError(path, f"metadata table lacks columns {missing}")
    for column in ("t", "lambda", "rank"):
        if not pd.api.types.is_integer_dtype(meta[column]):
            raise DataError(path, f"column {column!r} must be integer, got {meta[column].dtype}")
    if not meta["stratum"].isin(["E", "M", "H"]).all():
        raise DataError(path, "column 'stratum' holds values other than E/M/H")
    return meta[list(METADATA_COLUMNS)]
