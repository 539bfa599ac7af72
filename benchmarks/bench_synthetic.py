"""Synthetic dataset generation + CSV writing speed, single worker.

    OMP_NUM_THREADS=1 python benchmarks/bench_synthetic.py [--preset default] [--n SCENES] [--out DIR]

Prints scenes/s (wall clock, and per CPU-second of this process) for the whole `generate_dataset` call (simulation, window cutting, CSV and map
writing). `--n` overrides the preset's size (n scenes in all: 80 % train, 20 % val, split over both cities).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import tempfile
import time
from pathlib import Path

from fltp_flower.data.synthetic import generate_dataset, get_preset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--n", type=int, default=None, help="total scenes (default: the preset's size)")
    parser.add_argument("--out", type=Path, default=None, help="output root (default: a temp folder)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    preset = get_preset(args.preset)
    if args.n is not None:
        train = math.ceil(0.4 * args.n)
        preset = dataclasses.replace(
            preset,
            name=f"{preset.name}-n{args.n}",
            train_per_city=train,
            val_per_city=max(0, math.ceil(args.n / 2) - train),
        )
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out if args.out is not None else Path(tmp)
        started, cpu_started = time.perf_counter(), time.process_time()
        info = generate_dataset(root, preset=preset, seed=args.seed, workers=1)
        seconds, cpu = time.perf_counter() - started, time.process_time() - cpu_started
    total = info.total("train") + info.total("val")
    print(
        f"preset {preset.name}: {total} scenes ({info.total('train')} train, {info.total('val')} val; "
        f"{', '.join(f'{c} {sum(v.values())}' for c, v in info.counts.items())})"
    )
    print(
        f"generate + write, 1 worker: wall {seconds:.2f} s -> {total / seconds:.0f} scenes/s; "
        f"CPU {cpu:.2f} s -> {total / cpu:.0f} scenes/s per core"
    )


if __name__ == "__main__":
    main()
