"""Do `norm = "public"` and `report-epsilon` pick the same clients as the plain reports? One model, every client.

    OMP_NUM_THREADS=2 python benchmarks/report_privacy_agreement.py --clients 20 --epsilons 0.1,1,10 --reps 50 \
        [--run-config 'data="synthetic:default" alpha=0.1 seed=0 f1=0.3 nu=2'] [--model builtin:hivt-64]

For each client of the run config's partition (C = --clients): its mean loss under the model over its scenes
(`training.selection_values`, what the ClientApp reports) and its κ̄_c, under the federation's min/max constants
(norm = "federated", today's behaviour) and under the public bounds (norm = "public", features clipped to them as
the ClientApp does). Then the FLTP-DR, High Loss and top-κ (FLTP-DR with ν = k1) selections
(`serverapp.run.build_selector`, the strategies' own rules) from the plain reports and from
- public: κ̄_c under the public bounds, the loss as it is;
- ε: each report clipped and noised as the ClientApp does (`report_privacy.noisy_loss` / `noisy_kappa`; loss in
  [0, loss-clip], κ̄ in [0, s]), one seeded draw per repetition (repetition r = round r of the noise seed);
- public + ε: both.
Printed per setting and selector: the mean per-repetition Jaccard index with the plain selection, the fraction of
repetitions that picked exactly the same set, and (for reference) what a uniform draw of k1 scores.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from flwr.common.config import parse_config_args

from fltp_flower import report_privacy as RP
from fltp_flower.clientapp.data import load_client_data
from fltp_flower.config import RunConfig
from fltp_flower.data.complexity import NormConstants, complexity
from fltp_flower.models.registry import model_family
from fltp_flower.pretrained import load_init
from fltp_flower.serverapp.run import build_selector
from fltp_flower.training import selection_values

DEFAULT = 'data="synthetic:default" alpha=0.1 seed=0 val-size=60 f1=0.3 nu=2 batch-size=32'
Values = dict[str, dict[int, float]]


def selected(cfg: RunConfig, strategy: str, clients: int, values: Values, nu: int | None = None) -> set[int]:
    policy = build_selector(RunConfig(**{**cfg.__dict__, "strategy": strategy,
                                         **({} if nu is None else {"nu": nu})}), clients)
    return set(policy.select(list(range(clients)), values, 2, np.random.default_rng(cfg.seed)).clients)


def rules(cfg: RunConfig, clients: int) -> dict[str, tuple[str, int | None]]:
    k1 = max(1, int(cfg.f1 * clients + 1e-9))
    return {f"fltp-dr (nu={cfg.nu})": ("fltp-dr", None), "high-loss": ("high-loss", None),
            f"top-kappa (nu={k1})": ("fltp-dr", k1)}


def noisy(values: Values, noise: RP.ReportNoise, seed: int, rep: int) -> Values:
    """The reports of repetition `rep` as the ClientApps would send them under `noise`."""
    return {**values,
            "loss": {c: RP.noisy_loss(v, noise, seed, c, rep) for c, v in values["loss"].items()},
            "kappa": {c: RP.noisy_kappa(v, noise, seed + rep, c) for c, v in values["kappa"].items()}}


def agreement(picks: list[set[int]], plain: set[int]) -> tuple[float, float]:
    """(mean Jaccard index with `plain`, fraction identical) over the repetitions' picks."""
    jac = [len(p & plain) / len(p | plain) for p in picks]
    return float(np.mean(jac)), float(np.mean([p == plain for p in picks]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-config", default=DEFAULT)
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--epsilons", default="0.1,1,10")
    parser.add_argument("--reps", type=int, default=50, help="seeded noise draws (rounds) per setting")
    parser.add_argument("--model", default="builtin:hivt-64", help="checkpoint (init syntax); '' = seeded random")
    args = parser.parse_args()
    cfg = RunConfig.from_flower(parse_config_args([args.run_config]))  # Flower's own `--run-config` parser
    family = model_family(cfg.model)
    torch.manual_seed(cfg.seed)
    model = family.build(dropout=0.0)
    if args.model:
        model.load_state_dict(load_init(args.model, cfg.model))
    start = time.process_time()
    loss, features = {}, {}
    for c in range(args.clients):
        data = load_client_data({"partition-id": c, "num-partitions": args.clients}, cfg)
        features[c] = data.features
        loss[c] = selection_values(family, model, data.samples, cfg.batch_size)["loss"]
    federated = NormConstants.from_features(np.concatenate(list(features.values())))
    kappa = {c: float(complexity(f, federated).mean()) for c, f in features.items()}
    kappa_public = {c: float(complexity(RP.public_features(f), RP.PUBLIC_NORM).mean()) for c, f in features.items()}
    base = {"num-examples": {c: float(len(f)) for c, f in features.items()}}
    plain_values: Values = {**base, "kappa": kappa, "loss": loss}
    public_values: Values = {**base, "kappa": kappa_public, "loss": loss}
    k1 = max(1, int(cfg.f1 * args.clients + 1e-9))
    print(f"{args.clients} clients, {cfg.data}, model {args.model or 'random (seed ' + str(cfg.seed) + ')'}, "
          f"k1 = {k1}, nu = {cfg.nu}, loss-clip = {cfg.loss_clip}, {args.reps} noise draws per setting; "
          f"losses {min(loss.values()):.3f}..{max(loss.values()):.3f} (std {np.std(list(loss.values())):.3f}), "
          f"kappa federated {min(kappa.values()):.2f}..{max(kappa.values()):.2f}, "
          f"public {min(kappa_public.values()):.2f}..{max(kappa_public.values()):.2f}; "
          f"{time.process_time() - start:.0f} CPU-s for the reports")
    rng = np.random.default_rng(cfg.seed)
    uniform = [{int(x) for x in rng.choice(args.clients, k1, replace=False)} for _ in range(2000)]
    settings: list[tuple[str, Values, RP.ReportNoise | None]] = [("public", public_values, None)]
    for eps in (float(e) for e in args.epsilons.split(",")):
        settings += [(f"eps={eps:g}", plain_values, RP.ReportNoise(eps, cfg.loss_clip)),
                     (f"public+eps={eps:g}", public_values, RP.ReportNoise(eps, cfg.loss_clip))]
    for label, (strategy, nu) in rules(cfg, args.clients).items():
        plain = selected(cfg, strategy, args.clients, plain_values, nu)
        chance = agreement(uniform, plain)
        print(f"\n{label}: plain picks {sorted(plain)}; a uniform draw: Jaccard {chance[0]:.2f}, "
              f"identical {chance[1]:.2f}")
        for name, values, noise in settings:
            reps = 1 if noise is None else args.reps
            picks = [selected(cfg, strategy, args.clients, values if noise is None else
                              noisy(values, noise, cfg.seed, r + 1), nu) for r in range(reps)]
            jac, same = agreement(picks, plain)
            print(f"  {name:18s} Jaccard {jac:.2f}  identical {same:.2f}" + ("" if noise else
                  f"  picks {sorted(picks[0])}"))


if __name__ == "__main__":
    main()
