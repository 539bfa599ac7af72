"""Flower simulation overhead: the same rounds run by `flwr run` (simulation engine) and by a plain PyTorch loop in
one process, side by side, with the same results.

    python benchmarks/sim_overhead.py [--rounds 4] [--nodes 4] [--f1 0.5] [--local-epochs 2] [--data synthetic:tiny]

1. `flwr run` of FLTP (random selection) on a Ray of 1 CPU (`init-args-num-cpus=1 client-resources-num-cpus=1`),
   so Ray runs one ClientApp at a time with 1 torch thread. Its round log gives the start-up (first record to the round-0 evaluation: Ray, actors,
   client data, complexity protocol) and the rounds (round-0 evaluation to the last record).
2. The plain loop, in this process with 1 torch thread: the same data, manifest and initial model; per round the
   clients the simulation trained (read from its log), `train_local` with the same per-client seed, FedAvg in the
   same order, central evaluation on the same validation set; timed from the round-0 evaluation's end.

Prints both, the overhead (simulation rounds / plain rounds - 1; goal <= 10 %), the same at equal local-training
time (each side's training as `train_local` reports it, so that a difference in how fast the same training ran
in a Ray actor and in this process does not count as Flower's), and whether the final metrics are equal (they must
be: same work). Ray's start-up is reported separately, not in the overhead.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fltp_flower.clientapp.app import client_seed
from fltp_flower.config import RunConfig
from fltp_flower.corpus import samples
from fltp_flower.data.complexity import TRAIN_SPLIT
from fltp_flower.flower_processes import (
    flower_env,
    run_simulation,
    simulation_command,
)
from fltp_flower.recording.mcap_log import iter_log, read_log
from fltp_flower.serverapp.run import RunState, evaluation_set
from fltp_flower.strategies.aggregate import fedavg
from fltp_flower.training import TrainConfig, evaluate, train_local

THREADS = 1  # one thread on each side: on a loaded machine 2 OpenMP threads can run several times slower than 1


def simulate(config: dict[str, object], nodes: int, root: Path) -> Path:
    """The run folder of one `flwr run` of `config` on `nodes` simulated clients (one ClientApp at a time)."""
    cmd = simulation_command(REPO, {**config, "output-dir": str(root / "runs")}, nodes, ray_cpus=THREADS,
                             client_cpus=THREADS)
    return run_simulation(cmd, flower_env(root / "flwr", threads=THREADS), root / "runs")


def log_times(mcap: Path) -> tuple[float, float]:
    """(start-up s: first record -> round-0 evaluation, rounds s: round-0 evaluation -> last record)."""
    records = [(topic, log_time, body) for topic, log_time, body in iter_log(mcap)]
    eval0 = next(t for topic, t, body in records if topic == "/fl/round/eval" and body["round"] == 0)
    return (eval0 - records[0][1]) / 1e9, (records[-1][1] - eval0) / 1e9


def plain_loop(config: dict[str, object], nodes: int, trained: dict[int, list[int]]) -> tuple[float, float, dict]:
    """(seconds of rounds 1..R, seconds of local training in them, final metrics) of the same rounds in a plain
    loop in this process."""
    torch.set_num_threads(THREADS)
    cfg = RunConfig.from_flower(config)
    state = RunState.create(cfg, nodes)
    val = evaluation_set(state)
    data = {c: samples(state.corpus, state.family, list(state.manifest.clients[c]), TRAIN_SPLIT)
            for c in sorted({c for ids in trained.values() for c in ids})}
    torch.manual_seed(cfg.seed)
    model = state.family.build(dropout=cfg.dropout)
    weights = {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}

    def evaluated(w: dict[str, np.ndarray]) -> dict:
        m = state.family.build(dropout=0.0)
        m.load_state_dict({k: torch.from_numpy(v) for k, v in w.items()})
        return evaluate(state.family, m, val[0], cfg.batch_size, val[1])

    evaluated(weights)  # round 0, as the simulation does before its clock starts
    start = time.perf_counter()
    metrics: dict = {}
    training_s = 0.0
    tc = TrainConfig(cfg.local_epochs, cfg.batch_size, cfg.lr, cfg.weight_decay)
    for rnd in sorted(trained):
        updates, counts = [], []
        for cid in trained[rnd]:  # sorted ids: the strategy's aggregation order
            local = state.family.build(dropout=cfg.dropout)
            local.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in weights.items()})
            result = train_local(state.family, local, data[cid], tc, client_seed(cfg.seed, rnd, cid))
            updates.append({k: v.detach().numpy() for k, v in local.state_dict().items()})
            counts.append(result.num_examples)
            training_s += result.duration_s
        weights = fedavg(updates, counts, weights)
        metrics = evaluated(weights)
    return time.perf_counter() - start, training_s, metrics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--nodes", type=int, default=4)
    parser.add_argument("--f1", type=float, default=0.5)
    parser.add_argument("--local-epochs", type=int, default=2)
    parser.add_argument("--data", default="synthetic:tiny")
    args = parser.parse_args()
    config: dict[str, object] = {"strategy": "fltp", "f1": args.f1, "num-server-rounds": args.rounds,
                                 "local-epochs": args.local_epochs, "data": args.data, "val-size": 18,
                                 "eval-interval": 1, "record-scenes": 0, "seed": 0}
    root = Path(tempfile.mkdtemp(prefix="bench-sim-overhead-"))
    run = simulate(config, args.nodes, root)
    log = read_log(run / "rounds.mcap")
    trained = {m["round"]: sorted(c["id"] for c in m["clients"]) for m in log["/fl/round/train"]}
    startup_s, sim_s = log_times(run / "rounds.mcap")
    sim_training_s = sum(float(c["duration_s"]) for m in log["/fl/round/train"] for c in m["clients"])
    plain_s, plain_training_s, plain_metrics = plain_loop(config, args.nodes, trained)
    sim_metrics = log["/fl/round/eval"][-1]["metrics"]
    same = all(np.isclose(sim_metrics[k], plain_metrics[k], rtol=0, atol=1e-9) for k in ("minADE", "minFDE", "MR"))
    work = sum(len(v) for v in trained.values())
    print(f"FLTP, {args.nodes} clients, {args.rounds} rounds, {work} client trainings (E={args.local_epochs}), "
          f"data {args.data}, {THREADS} torch thread(s), one ClientApp at a time")
    print(f"simulation start-up (Ray, actors, data, complexity protocol): {startup_s:.1f} s  (not in the overhead)")
    print(f"rounds 1..{args.rounds}: simulation {sim_s:.1f} s, plain PyTorch loop {plain_s:.1f} s -> "
          f"overhead {sim_s / plain_s - 1:+.1%} (goal <= 10 %)")
    print(f"  of which local training (train_local, as each reports it): simulation {sim_training_s:.1f} s, plain "
          f"{plain_training_s:.1f} s; the rest (messages, scheduling, FedAvg, evaluation, checkpoints, log): "
          f"{sim_s - sim_training_s:.1f} s vs {plain_s - plain_training_s:.1f} s")
    equal = (plain_training_s + sim_s - sim_training_s) / plain_s - 1
    print(f"  overhead at equal local-training time: {equal:+.1%} (goal <= 10 %)")
    print(f"final minADE / minFDE: simulation {sim_metrics['minADE']:.4f} / {sim_metrics['minFDE']:.4f}, plain "
          f"{plain_metrics['minADE']:.4f} / {plain_metrics['minFDE']:.4f} -> {'same' if same else 'DIFFERENT'} work")


if __name__ == "__main__":
    main()
