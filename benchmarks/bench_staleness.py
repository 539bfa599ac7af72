"""FLTP-DR with and without stale-loss reuse (`max-staleness`): loss queries saved vs accuracy, side by side.

Runs the real app twice with `flwr run` (same seed, data and federation; only max-staleness differs) and prints,
per run: loss evaluations asked of clients, wall time of rounds 1..R (from the round log's log times, so the
first run's data generation and start-up do not count), final validation minADE / minFDE.

    python benchmarks/bench_staleness.py --rounds 6 --nodes 4 --staleness 3
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fltp_flower.flower_processes import (
    flower_env,
    run_simulation,
    simulation_command,
    stop_processes_with_home,
)
from fltp_flower.recording.mcap_log import iter_log, read_log


def _rounds_wall_s(mcap: Path) -> float:
    """Seconds from the end of round 0 (set-up + round-0 evaluation) to the round log's last message."""
    times = [(int(body.get("round", 0)), log_time) for _, log_time, body in iter_log(mcap)]
    return (max(t for _, t in times) - max(t for r, t in times if r == 0)) / 1e9


def _run(env: dict[str, str], out: Path, nodes: int, **config: object) -> Path:
    return run_simulation(simulation_command(REPO, {**config, "output-dir": str(out)}, nodes), env, out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--nodes", type=int, default=4)
    parser.add_argument("--staleness", type=int, default=3)
    parser.add_argument("--data", default="synthetic:tiny")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-staleness-"))
    env = flower_env(root / "flwr", base={**os.environ, "FLTP_DATA_HOME": str(root / "data")})
    common = {"strategy": "fltp-dr", "f1": 0.5, "nu": 1, "num-server-rounds": args.rounds, "data": args.data,
              "val-size": 18, "eval-interval": args.rounds, "record-scenes": 0}
    rows = []
    try:
        for staleness in (0, args.staleness):
            run = _run(env, root / f"s{staleness}", args.nodes, **common, **{"max-staleness": staleness})
            log, wall = read_log(run / "rounds.mcap"), _rounds_wall_s(run / "rounds.mcap")
            queries = sum(len(m["queried"]) for m in log["/fl/round/candidates"])
            final = log["/fl/round/eval"][-1]["metrics"]
            rows.append((staleness, queries, wall, final["minADE"], final["minFDE"]))
    finally:  # the local SuperLink these runs started, by PID (its environment names our FLWR_HOME)
        stop_processes_with_home(root / "flwr")
    print(f"FLTP-DR, {args.nodes} clients, {args.rounds} rounds, data {args.data}")
    print(f"{'max-staleness':>13} {'loss queries':>12} {'rounds s':>8} {'minADE':>8} {'minFDE':>8}")
    for staleness, queries, wall, ade, fde in rows:
        print(f"{staleness:>13} {queries:>12} {wall:>8.1f} {ade:>8.3f} {fde:>8.3f}")
    saved = 1 - rows[1][1] / max(rows[0][1], 1)
    print(f"reuse saves {saved:.0%} of the loss queries; minFDE changes by {rows[1][4] - rows[0][4]:+.3f} m")


if __name__ == "__main__":
    main()
