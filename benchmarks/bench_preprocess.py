"""Preprocessing throughput: CSV ingest, HiVT featurisation, collate, cache build/get (prints ms/scene).

    OMP_NUM_THREADS=1 python benchmarks/bench_preprocess.py [--data DIR] [--synthetic] [--repeats 3]

Inputs: the real Argoverse v1 sample CSVs (no map). As they have no map, featurisation is also timed with a
grid of lanes laid around each scene (roads every 50 m both ways, 4 lanes each, 25 m segments of 10
points, within +-150 m of the AV), denser than a typical Argoverse scene. With --synthetic, a synthetic
dataset (with maps) is generated into a temp folder and read through its vector maps.
Reference: the official HiVT preprocessing takes ~3.5 h for ~245k sequences (~50 ms/scene, docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fltp_flower.data.argoverse_v1 import iter_sequence_files, read_sequence_csv
from fltp_flower.data.dataset import feature_cache, prepare_samples, read_scene
from fltp_flower.data.hivt_features import collate_hivt, hivt_sample
from fltp_flower.data.scene import LaneMap, Scene

DEFAULT_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "argoverse" / "forecasting_sample"


def lane_grid(center: np.ndarray, half: float = 150.0, spacing: float = 50.0, seg: float = 25.0) -> LaneMap:
    """Straight lanes on a square grid around `center` (2,): 4 lanes per road, `seg` m segments, 10 points."""
    roads = np.arange(-half, half + 1e-9, spacing)
    offsets = np.array([-5.7, -1.9, 1.9, 5.7])
    starts = np.arange(-half, half, seg)
    t = np.linspace(0.0, seg, 10)
    lines = []
    for axis in (0, 1):
        for r in roads:
            for o in offsets:
                for s in starts:
                    pts = np.empty((10, 2))
                    pts[:, axis], pts[:, 1 - axis] = s + t, r + o
                    lines.append(pts + center)
    n = len(lines)
    return LaneMap(lane_ids=np.arange(n, dtype=np.int64), centerlines=tuple(lines),
                   is_intersection=np.zeros(n, bool), turn_direction=np.zeros(n, np.int8),
                   has_traffic_control=np.zeros(n, bool), left_neighbor=np.full(n, -1, np.int64),
                   right_neighbor=np.full(n, -1, np.int64), predecessors=((),) * n, successors=((),) * n)


def per_scene_ms(fn: Callable[[], object], count: int, repeats: int) -> float:
    """Best-of-`repeats` wall time of fn() divided by `count`, in ms."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times) / count * 1e3


def report(name: str, ms: float, extra: str = "") -> None:
    print(f"{name:<44} {ms:8.3f} ms/scene  {1e3 / ms:9.0f} scenes/s  {extra}")


def bench_real(data: Path, repeats: int) -> None:
    files = sorted((data / "data").glob("*.csv"))
    if not files:
        print(f"no CSVs under {data}/data; skipping the real-data figures")
        return
    print(f"real Argoverse v1 sample: {len(files)} CSVs ({data})")
    scenes: list[Scene] = []
    read_ms = per_scene_ms(lambda: scenes.__setitem__(slice(None), [read_sequence_csv(f) for f in files]),
                           len(files), repeats)
    report("ingest (read_sequence_csv)", read_ms)
    feat_ms = per_scene_ms(lambda: [hivt_sample(s) for s in scenes], len(files), repeats)
    n = statistics.mean(hivt_sample(s)["num_nodes"] for s in scenes)
    report("hivt_sample, no map", feat_ms, f"(mean N = {n:.1f})")
    gridded = [dataclasses.replace(s, lanes=lane_grid(s.positions[s.av_index, 19])) for s in scenes]
    grid_ms = per_scene_ms(lambda: [hivt_sample(s) for s in gridded], len(files), repeats)
    samples = [hivt_sample(s) for s in gridded]
    lv = statistics.mean(len(s["lane_vectors"]) for s in samples)
    la = statistics.mean(s["lane_actor_index"].shape[1] for s in samples)
    report("hivt_sample, lane grid", grid_ms,
           f"({len(gridded[0].lanes)} lanes in scene.lanes; mean {lv:.0f} lane vectors, {la:.0f} lane-actor pairs)")
    report("ingest + hivt_sample (lane grid)", read_ms + grid_ms)
    batches = [samples[i : i + 32] for i in range(0, len(samples), 32)]
    coll_ms = per_scene_ms(lambda: [collate_hivt(b) for b in batches], len(samples), repeats)
    report("collate_hivt (batches of 32)", coll_ms)
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (0, 2):
            cache = feature_cache(Path(tmp) / f"w{workers}")
            t0 = time.perf_counter()
            prepare_samples(files, cache=cache, workers=workers)
            report(f"cache build, no map (workers={workers})", (time.perf_counter() - t0) / len(files) * 1e3)
        get_ms = per_scene_ms(lambda: feature_cache(Path(tmp) / "w0").get(files), len(files), repeats)
        shard = next((Path(tmp) / "w0").rglob("*.pkl"))
        report("cache get (fresh index, no map)", get_ms, f"({shard.stat().st_size / len(files) / 1e3:.1f} kB/scene)")


def bench_synthetic(repeats: int) -> None:
    try:
        from fltp_flower.data.synthetic import generate_dataset  # type: ignore[attr-defined]
    except ImportError:
        print("synthetic generator not available yet; skipping")
        return
    with tempfile.TemporaryDirectory() as tmp:
        generate_dataset(Path(tmp), preset="tiny", seed=0)
        files = iter_sequence_files(tmp, "train")
        map_dir = str(Path(tmp) / "map_files")
        print(f"synthetic 'tiny': {len(files)} CSVs with maps")
        read_scene(files[0], map_dir)  # load the maps once (not timed)
        scenes: list[Scene] = []
        read_ms = per_scene_ms(lambda: scenes.__setitem__(slice(None), [read_scene(f, map_dir) for f in files]),
                               len(files), repeats)
        report("ingest with map (read_scene)", read_ms)
        feat_ms = per_scene_ms(lambda: [hivt_sample(s) for s in scenes], len(files), repeats)
        samples = [hivt_sample(s) for s in scenes]
        lv = statistics.mean(len(s["lane_vectors"]) for s in samples)
        report("hivt_sample with map", feat_ms, f"(mean {lv:.0f} lane vectors)")
        report("ingest + hivt_sample (synthetic)", read_ms + feat_ms)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--synthetic", action="store_true")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    bench_real(args.data, args.repeats)
    if args.synthetic:
        bench_synthetic(args.repeats)
    print("official HiVT preprocessing (docs/benchmarks.md): ~50 ms/scene")


if __name__ == "__main__":
    main()
