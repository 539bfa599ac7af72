"""A study cell's round time when Ray is told the machine has more CPUs than it has, side by side, same results.

    python benchmarks/client_cpus.py [--study selection] [--cell fltp-dr/alpha0.1] [--seed 1] [--rounds 3]
                                     [--cluster-cpus 2,3] [--work DIR]

With `client-resources-num-cpus=1` on a 2-core machine Ray runs 2 ClientApps at a time, so when k1 = 3 clients
train, the third starts only when one of the first two is done and one core idles while it trains alone. Telling
Ray the machine has 3 CPUs (`init-args-num-cpus=3`; Flower 1.42 takes only whole CPUs per client) lets all three
train at once, each single-threaded (OMP_NUM_THREADS=1), sharing the 2 cores.
Every client's training is seeded and FedAvg runs in client-id order, so the result must not change: the script
checks that the final global models are equal tensor for tensor. Each setting is one real `flwr run` of the cell
(its `small` run config, `num-server-rounds` = `--rounds`, evaluated after round 0 and the last round), on free
local SuperLink ports. Printed per setting, means over rounds 1..R from the round log: the round, the training
phase (/fl/round/timing train_s) and the query phase; the final minADE / minFDE; and each round's ratio to the
first setting. Run it on an idle machine.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "deploy")]

from round_latency import round_latency

from fltp_flower.experiments.studies import get_study
from fltp_flower.flower_processes import (
    flower_env,
    run_simulation,
    simulation_command,
)
from fltp_flower.recording.mcap_log import read_log

BIN = Path(sys.executable).parent


def run_cell(work: Path, config: dict, clients: int, cpus: int) -> dict:
    """One `flwr run` of `config` on a Ray told it has `cpus` CPUs (1 per ClientApp); figures and final model."""
    home, out = work / f"home-{cpus}", work / f"runs-{cpus}"
    started = time.monotonic()
    cmd = simulation_command(REPO, {**config, "output-dir": str(out)}, clients, ray_cpus=cpus)
    run = run_simulation(cmd, flower_env(home), out)
    log_path = run / "rounds.mcap"
    log = read_log(log_path)
    timing = [m for m in log["/fl/round/timing"] if m["round"] > 0]
    final = log["/fl/round/eval"][-1]["metrics"]
    return {"cpus": cpus, "round_s": float(round_latency(log_path)["mean_total_s"]),
            "train_s": sum(t.get("train_s", 0.0) for t in timing) / len(timing),
            "query_s": sum(t.get("query_s", 0.0) for t in timing) / len(timing),
            "minADE": float(final["minADE"]), "minFDE": float(final["minFDE"]), "wall_s": time.monotonic() - started,
            "model": torch.load(run / "final_model.pt", weights_only=True), "log": str(log_path)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", default="selection")
    parser.add_argument("--cell", default="fltp-dr/alpha0.1")
    parser.add_argument("--size", default="small")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--cluster-cpus", default="2,3", help="CPUs Ray is told of, the first the baseline")
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    cell = next(c for c in get_study(args.study).cells(args.size) if c.name == args.cell)
    config = {**cell.run_config(args.seed), "num-server-rounds": args.rounds, "eval-interval": args.rounds}
    work = args.work or Path(tempfile.mkdtemp(prefix="fltp-cpus-"))
    print(f"{args.study}/{cell.name} ({args.size}) seed {args.seed}, C = {cell.clients}, rounds 1..{args.rounds}; "
          f"scratch {work}", flush=True)
    print(f"{'Ray CPUs':>8}{'round s':>9}{'train s':>9}{'query s':>9}{'minADE':>9}{'minFDE':>9}{'round ratio':>13}"
          f"  same model as the first", flush=True)
    base = None
    for cpus in [int(x) for x in args.cluster_cpus.split(",")]:
        r = run_cell(work, config, cell.clients, cpus)
        base = base or r
        same = r["model"].keys() == base["model"].keys() and all(
            torch.equal(r["model"][k], base["model"][k]) for k in r["model"])
        print(f"{cpus:>8d}{r['round_s']:>9.1f}{r['train_s']:>9.1f}{r['query_s']:>9.1f}{r['minADE']:>9.4f}"
              f"{r['minFDE']:>9.4f}{r['round_s'] / base['round_s']:>13.3f}  {'yes' if same else 'NO'}"
              f"   (wall {r['wall_s']:.0f} s; {r['log']})", flush=True)


if __name__ == "__main__":
    main()
