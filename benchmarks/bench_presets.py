"""Generate every synthetic preset in turn and print its time and dataset digest, so a hang or a slowdown shows.

    OMP_NUM_THREADS=1 python benchmarks/bench_presets.py [--presets tiny,default,medium,scale,large]
        [--workers 2] [--timeout 1800] [--out DIR]

Each preset is written by `generate_dataset` into its own temporary folder (or `DIR/<preset>`), in a child
process that is stopped after `--timeout` s: a preset that does not finish prints `TIMEOUT` rather than hang.
Prints one line per preset: scenes, wall seconds, scenes/s and the digest (compare with another commit's line).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fltp_flower.data.synthetic import PRESETS

_CHILD = """
import json, sys
from fltp_flower.data.synthetic import generate_dataset
info = generate_dataset(sys.argv[1], preset=sys.argv[2], seed=int(sys.argv[3]), workers=int(sys.argv[4]))
print(json.dumps({"train": info.total("train"), "val": info.total("val"), "digest": info.digest}))
"""


def run_preset(name: str, root: Path, seed: int, workers: int, timeout: float) -> str:
    """One line: the preset's size, wall time, speed and digest, or why it has none."""
    started = time.perf_counter()
    try:
        done = subprocess.run(
            [sys.executable, "-c", _CHILD, str(root), name, str(seed), str(workers)],
            capture_output=True, text=True, timeout=timeout, check=False,
        )
    except subprocess.TimeoutExpired:
        return f"{name:8s} TIMEOUT after {timeout:.0f} s"
    seconds = time.perf_counter() - started
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        return f"{name:8s} FAILED after {seconds:.1f} s: {last}"
    info = json.loads(done.stdout.strip().splitlines()[-1])
    total = info["train"] + info["val"]
    return (
        f"{name:8s} {total:6d} scenes ({info['train']} train, {info['val']} val)  wall {seconds:7.1f} s  "
        f"{total / seconds:6.0f} scenes/s with {workers} workers  digest {info['digest']}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default=",".join(PRESETS), help="comma-separated preset names")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per preset")
    parser.add_argument("--out", type=Path, default=None, help="keep the datasets under DIR/<preset>")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = args.out if args.out is not None else Path(tmp)
        for name in args.presets.split(","):
            print(run_preset(name, base / name, args.seed, args.workers, args.timeout), flush=True)


if __name__ == "__main__":
    main()
