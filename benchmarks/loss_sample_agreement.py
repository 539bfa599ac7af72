"""Does `loss-sample` pick the same clients as the full loss query? One model, every client, side by side.

    OMP_NUM_THREADS=2 python benchmarks/loss_sample_agreement.py --clients 50 --samples 16,32,64 \
        [--run-config 'data="synthetic:large" alpha=0.1 seed=101 val-size=600 f1=0.1 nu=2'] [--model FILE.pt]

For each client of the run config's partition (C = --clients): its mean loss under the model over all its scenes
and over the seeded `loss-sample` draw of each size (`clientapp.app.query_sample`, the ClientApp's own draw), and
its κ̄_c under the federation's min/max constants. Then the High Loss and FLTP-DR selections
(`serverapp.run.build_selector`, the strategies' own rules) from the full and from each sampled query: their
Jaccard index, the Spearman correlation of the losses, and the query's CPU seconds. `--model`: a checkpoint
(`init` syntax; default: the seeded random initial model of round 1).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from flwr.common.config import parse_config_args
from scipy import stats

from fltp_flower.clientapp.app import query_sample
from fltp_flower.clientapp.data import load_client_data
from fltp_flower.config import RunConfig
from fltp_flower.data.complexity import NormConstants, complexity
from fltp_flower.models.registry import model_family
from fltp_flower.pretrained import load_init
from fltp_flower.serverapp.run import build_selector
from fltp_flower.training import selection_values

DEFAULT = 'data="synthetic:large" alpha=0.1 seed=101 val-size=600 f1=0.1 nu=2 batch-size=32'


def selected(cfg: RunConfig, strategy: str, clients: int, values: dict[str, dict[int, float]]) -> set[int]:
    policy = build_selector(RunConfig(**{**cfg.__dict__, "strategy": strategy}), clients)
    return set(policy.select(list(range(clients)), values, 2, np.random.default_rng(cfg.seed)).clients)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-config", default=DEFAULT)
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--samples", default="16,32,64")
    parser.add_argument("--model", default="", help="checkpoint (init syntax); default: the seeded random model")
    args = parser.parse_args()
    cfg = RunConfig.from_flower(parse_config_args([args.run_config]))  # Flower's own `--run-config` parser
    sizes = [int(s) for s in args.samples.split(",")]
    family = model_family(cfg.model)
    torch.manual_seed(cfg.seed)
    model = family.build(dropout=cfg.dropout)
    if args.model:
        model.load_state_dict(load_init(args.model, cfg.model))
    full: dict[int, float] = {}
    part: dict[int, dict[int, float]] = {s: {} for s in sizes}
    features, seconds = {}, {"full": 0.0, **{s: 0.0 for s in sizes}}
    for c in range(args.clients):
        data = load_client_data({"partition-id": c, "num-partitions": args.clients}, cfg)
        features[c] = data.features
        t0 = time.process_time()
        full[c] = selection_values(family, model, data.samples, cfg.batch_size)["loss"]
        seconds["full"] += time.process_time() - t0
        for s in sizes:
            idx = query_sample(len(data.samples), s, cfg.seed, c)
            chosen = data.samples if idx is None else [data.samples[i] for i in idx]
            t0 = time.process_time()
            part[s][c] = selection_values(family, model, chosen, cfg.batch_size)["loss"]
            seconds[s] += time.process_time() - t0
    consts = NormConstants.from_features(np.concatenate(list(features.values())))
    kappa = {c: float(complexity(f, consts).mean()) for c, f in features.items()}
    base = {"kappa": kappa, "num-examples": {c: float(len(f)) for c, f in features.items()}}
    print(f"{args.clients} clients, model {args.model or 'random (seed ' + str(cfg.seed) + ')'}, "
          f"k1 = {max(1, int(cfg.f1 * args.clients))}, nu = {cfg.nu}; full query {seconds['full']:.0f} CPU-s")
    for s in sizes:
        row = []
        for strategy in ("high-loss", "fltp-dr"):
            a = selected(cfg, strategy, args.clients, {**base, "loss": full})
            b = selected(cfg, strategy, args.clients, {**base, "loss": part[s]})
            row.append(f"{strategy} Jaccard {len(a & b) / len(a | b):.2f} ({len(a & b)} of {len(a)} the same)")
        rho = stats.spearmanr([full[c] for c in full], [part[s][c] for c in full]).statistic
        print(f"loss-sample {s:3d}: {'; '.join(row)}; Spearman {rho:.3f}; query {seconds[s]:.0f} CPU-s "
              f"({seconds[s] / seconds['full']:.2f} of the full)")


if __name__ == "__main__":
    main()
