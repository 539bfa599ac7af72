"""Windows -> Scenes -> Argoverse v1.1 files: the built-in synthetic dataset.

Layout written by `generate_dataset(root)`:
    <root>/map_files/pruned_argoverse_{CITY}_{ID}_vector_map.xml
    <root>/{train,val}/data/<seq id>.csv
    <root>/synthetic.json        (written last, atomically; without it the folder is incomplete)

Work is split into chunks (city, split, index); each chunk is an independent simulation seeded from
`np.random.SeedSequence(seed, spawn_key=(city, split, index))`, so the files do not depend on `workers`.
"""

from __future__ import annotations

import json
import multiprocessing
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from fltp_flower.data.argoverse_v1 import VectorMap, write_sequence_csv, write_vector_map_xml
from fltp_flower.data.files import atomic_write_text, file_lock
from fltp_flower.data.scene import Scene
from fltp_flower.data.synthetic.cities import CITIES, CITY_STYLES, city_network
from fltp_flower.data.synthetic.fingerprint import dataset_digest
from fltp_flower.data.synthetic.presets import Preset, get_preset
from fltp_flower.data.synthetic.traffic import SimConfig, simulate
from fltp_flower.data.synthetic.traffic_overlaps import UnresolvedOverlap
from fltp_flower.data.synthetic.windows import SceneCutter

GENERATOR_VERSION = "2"  # city version 2: tracker noise, interaction, curved roads, parked cars
SPLITS = ("train", "val")
INFO_FILE = "synthetic.json"
PROGRESS_FILE = ".synthetic-incomplete"  # present while a dataset is being written
LOCK_FILE = ".synthetic.lock"
MAX_VEHICLES = {"URBAN": 1200, "SUBURB": 900}  # moving-vehicle slots at most; fewer for a sparse chunk
WARMUP_S = 8.0
RECORD_BASE_S = 8.0  # + CityStyle.record_per_scene_s per scene: recorded simulation time of a chunk


@dataclass(frozen=True)
class DatasetInfo:
    """What `synthetic.json` records. counts: city -> split -> number of sequences."""

    root: Path
    preset: str
    seed: int
    version: str
    counts: dict[str, dict[str, int]]
    city_ids: dict[str, int]
    digest: str = ""  # dataset_digest of the files as written ("" in a synthetic.json from before 2026-12-21)

    def total(self, split: str) -> int:
        return sum(per_split.get(split, 0) for per_split in self.counts.values())

    def to_json(self) -> str:
        return (
            json.dumps(
                {
                    "generator": "fltp_flower.data.synthetic",
                    "version": self.version,
                    "preset": self.preset,
                    "seed": self.seed,
                    "counts": self.counts,
                    "city_ids": self.city_ids,
                    "digest": self.digest,
                },
                indent=2,
                sort_keys=True,
            )
            + "\n"
        )


@dataclass(frozen=True)
class ChunkSpec:
    """One independent simulation and the `n` scenes cut from it, with seq ids first_seq_id.. ."""

    city: str
    split: str
    index: int
    n: int
    first_seq_id: int
    seed: int

    @property
    def seed_sequence(self) -> np.random.SeedSequence:
        return np.random.SeedSequence(
            self.seed, spawn_key=(CITIES.index(self.city), SPLITS.index(self.split), self.index)
        )


def map_file_name(city: str) -> str:
    return f"pruned_argoverse_{city}_{CITY_STYLES[city].city_id}_vector_map.xml"


@cache
def city_vector_map(city: str) -> VectorMap:
    return VectorMap(city=city, lanes=city_network(city).lanes)


def _city_chunks(
    city: str, split: str, n: int, per_chunk: int, first_seq_id: int, seed: int
) -> list[ChunkSpec]:
    count = max(1, -(-n // per_chunk)) if n else 0
    sizes = [n // count + (1 if k < n % count else 0) for k in range(count)]
    starts = first_seq_id + np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int) if sizes else []
    return [
        ChunkSpec(city, split, k, size, int(start), seed)
        for k, (size, start) in enumerate(zip(sizes, starts))
    ]


def plan_chunks(preset: Preset, seed: int) -> list[ChunkSpec]:
    """All chunks of a dataset; seq ids run from 1 over (split, city) in order: train before val."""
    chunks: list[ChunkSpec] = []
    next_id = 1
    for split in SPLITS:
        for city in CITIES:
            n = preset.train_per_city if split == "train" else preset.val_per_city
            chunks += _city_chunks(city, split, n, preset.scenes_per_chunk, next_id, seed)
            next_id += n
    return chunks


def chunk_scenes(spec: ChunkSpec, with_lanes: bool = True, noise: bool = True,
                 stats: dict[str, int] | None = None) -> list[Scene]:
    """Simulate the chunk's city (more runs if one run yields too few windows) and cut `spec.n` scenes.

    `with_lanes` False leaves `Scene.lanes` empty (the CSV writer does not need them); `noise` False gives
    ground-truth positions (the same scenes otherwise). `stats`, when given, is increased by the counts
    "rejected_overlap" (windows dropped because two bodies overlap) and "holds" (bodies the simulation put
    back to prevent an overlap)."""
    style, net, vector_map = CITY_STYLES[spec.city], city_network(spec.city), city_vector_map(spec.city)
    rng = np.random.default_rng(spec.seed_sequence)
    scenes: list[Scene] = []
    seq_ids = list(range(spec.first_seq_id, spec.first_seq_id + spec.n))
    run = 0
    while len(scenes) < spec.n:
        lo, hi = style.vehicles_per_km
        density = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        expected = density * float(net.length.sum()) / 1000.0
        cfg = SimConfig(
            warmup_s=WARMUP_S,
            record_s=RECORD_BASE_S + style.record_per_scene_s * (spec.n - len(scenes)),
            max_vehicles=min(MAX_VEHICLES[spec.city], int(1.5 * expected) + 150),
            density=density,
            inflow=float(rng.uniform(*style.inflow_per_entry)),
            parked_share=float(rng.uniform(*style.parked_share)),
        )
        try:
            record, holds = simulate(net, style, cfg, rng, with_holds=True)
        except UnresolvedOverlap as error:
            raise UnresolvedOverlap(
                f"synthetic seed {spec.seed}, chunk {spec.city}/{spec.split}/{spec.index} (simulation run {run}), "
                f"{error}"
            ) from None
        offset = 1000.0 * (1 + 100 * SPLITS.index(spec.split) + spec.index) + 200.0 * run
        cutter = SceneCutter(
            net, vector_map, record, record.num_vehicles, rng, time_offset=offset, with_lanes=with_lanes,
            noise=noise,
        )
        scenes += cutter.cut(spec.n - len(scenes), style.window_mix, set(), seq_ids[len(scenes) :])
        if stats is not None:
            stats["rejected_overlap"] = stats.get("rejected_overlap", 0) + cutter.rejected_overlap
            stats["holds"] = stats.get("holds", 0) + holds
        run += 1
        if run >= 50:
            raise RuntimeError(
                f"synthetic {spec.city}: only {len(scenes)} of {spec.n} scenes after {run} runs"
            )
    return scenes


def generate_scenes(city: str, n: int, seed: int = 0, per_chunk: int = 300, noise: bool = True,
                    stats: dict[str, int] | None = None) -> list[Scene]:
    """`n` scenes of `city` ("URBAN" or "SUBURB") in memory, seq ids 1..n; deterministic from `seed`.
    `noise` False: ground-truth positions; `stats`: see `chunk_scenes`."""
    if city not in CITIES:
        raise ValueError(f"unknown synthetic city {city!r}; choose from {CITIES}")
    chunks = _city_chunks(city, "train", n, per_chunk, 1, seed)
    return [scene for spec in chunks for scene in chunk_scenes(spec, noise=noise, stats=stats)]


def _write_chunk(job: tuple[str, ChunkSpec]) -> tuple[str, str, int]:
    root, spec = Path(job[0]), job[1]
    folder = root / spec.split / "data"
    scenes = chunk_scenes(spec, with_lanes=False)
    for scene in scenes:  # in place: the dataset is incomplete (and rewritten) until synthetic.json is written
        write_sequence_csv(folder / f"{scene.seq_id}.csv", scene, atomic=False)
    return spec.city, spec.split, len(scenes)


def read_info(root: str | Path) -> DatasetInfo | None:
    """The `synthetic.json` of a complete dataset at `root`, or None when absent or unreadable."""
    path = Path(root) / INFO_FILE
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
        return DatasetInfo(
            root=Path(root),
            preset=str(raw["preset"]),
            seed=int(raw["seed"]),
            version=str(raw["version"]),
            counts={c: {s: int(k) for s, k in v.items()} for c, v in raw["counts"].items()},
            city_ids={c: int(i) for c, i in raw["city_ids"].items()},
            digest=str(raw.get("digest", "")),
        )
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def _clear_stale(root: Path) -> None:
    """Remove a previous (incomplete or different) synthetic dataset's files: our CSVs and map files only.

    Refuses (FileExistsError) to touch split folders holding CSVs when `root` shows no sign of being a
    synthetic dataset (no `synthetic.json`, in-progress marker or synthetic map file), e.g. a real Argoverse root.
    """
    marks = [root / INFO_FILE, root / PROGRESS_FILE] + [root / "map_files" / map_file_name(c) for c in CITIES]
    ours = any(mark.exists() for mark in marks)
    if not ours and any(any((root / split / "data").glob("*.csv")) for split in SPLITS):
        raise FileExistsError(f"{root}: holds sequence CSVs but is not a synthetic dataset; not overwriting")
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        root / PROGRESS_FILE, "synthetic dataset being written; incomplete until synthetic.json\n"
    )
    (root / INFO_FILE).unlink(missing_ok=True)
    for split in SPLITS:
        for csv in (root / split / "data").glob("*.csv"):
            csv.unlink()
    for city in CITIES:
        (root / "map_files" / map_file_name(city)).unlink(missing_ok=True)


def generate_dataset(
    root: str | Path,
    preset: str | Preset = "default",
    seed: int = 0,
    workers: int = 1,
    progress: bool = False,
) -> DatasetInfo:
    """Write the synthetic dataset `preset` (a name in `PRESETS`, or a `Preset`) at `root` and return its info.

    A complete dataset of the same preset (name and sizes), seed and generator version, whose synthetic.json
    records its digest (`fingerprint.dataset_digest`; older ones may predate a fix made under the same version),
    is reused as it is; anything else at `root` from an earlier synthetic run (CSVs in the split folders, our map
    files) is replaced. Same seed -> byte-identical files, for any `workers`.
    """
    root = Path(root)
    spec = preset if isinstance(preset, Preset) else get_preset(preset)
    preset = spec.name
    expected = {city: {"train": spec.train_per_city, "val": spec.val_per_city} for city in CITIES}

    def complete() -> DatasetInfo | None:
        info = read_info(root)
        same = info is not None and (info.preset, info.seed, info.version, info.counts) == (
            preset,
            seed,
            GENERATOR_VERSION,
            expected,
        )
        return info if same and info.digest else None  # no digest: written before 2026-12-21, maybe stale

    existing = complete()
    if existing is not None:
        return existing
    root.mkdir(parents=True, exist_ok=True)
    with file_lock(root / LOCK_FILE):  # concurrent callers: one writes, the others then reuse its result
        existing = complete()
        if existing is not None:
            return existing
        return _write_dataset(root, spec, seed, workers, progress)


def _write_dataset(root: Path, spec: Preset, seed: int, workers: int, progress: bool) -> DatasetInfo:
    preset = spec.name
    _clear_stale(root)
    for split in SPLITS:
        (root / split / "data").mkdir(parents=True, exist_ok=True)
    (root / "map_files").mkdir(parents=True, exist_ok=True)
    for city in CITIES:
        write_vector_map_xml(
            root / "map_files" / map_file_name(city), city_network(city).lanes, CITY_STYLES[city].city_id
        )
    jobs = [(str(root), chunk) for chunk in plan_chunks(spec, seed)]
    counts = {city: {split: 0 for split in SPLITS} for city in CITIES}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc=f"synthetic {preset}", unit="chunk")
    try:
        if workers > 1:
            methods = multiprocessing.get_all_start_methods()
            context = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            with context.Pool(min(workers, len(jobs))) as pool:
                results = list(_tracked(pool.imap(_write_chunk, jobs), bar))
        else:
            results = list(_tracked(map(_write_chunk, jobs), bar))
    except UnresolvedOverlap as error:  # the dataset stays incomplete (no synthetic.json): named, not hung
        raise UnresolvedOverlap(f"synthetic preset {preset!r} at {root}: {error}") from None
    if bar is not None:
        bar.close()
    for city, split, n in results:
        counts[city][split] += n
    info = DatasetInfo(
        root=root,
        preset=preset,
        seed=seed,
        version=GENERATOR_VERSION,
        counts=counts,
        city_ids={city: CITY_STYLES[city].city_id for city in CITIES},
        digest=dataset_digest(root),
    )
    atomic_write_text(root / INFO_FILE, info.to_json())
    (root / PROGRESS_FILE).unlink(missing_ok=True)
    return info


def _tracked(results, bar):
    for item in results:
        if bar is not None:
            bar.update(1)
        yield item
