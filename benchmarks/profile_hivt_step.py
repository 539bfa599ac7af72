"""Where a HiVT training step's CPU time goes: torch profiler over a few steps on the benchmark batch.

    python benchmarks/profile_hivt_step.py [--model hivt-64] [--threads 1] [--steps 3] [--top 15]

Same batch as benchmarks/bench_hivt_step.py (32 synthetic scenes, ~20 agents and 100 lane segments each).
Prints (shares of the profiled CPU time, all steps together):
  - phases: the forward of each HiVT block (AA encoder, temporal encoder, AL encoder, global interactor,
    decoder), the loss, backward, the AdamW step;
  - operator kinds by self CPU time: matmul (linear/addmm/bmm), gather/scatter (index_select, index_add,
    scatter), softmax, layer norm, element-wise, the optimizer's foreach kernels, other;
  - the top operators by self CPU time.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile, record_function

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_hivt_step import HIST, make_synthetic_batch

KINDS = {  # operator name fragment -> kind (first match wins)
    "addmm": "matmul", "aten::mm": "matmul", "bmm": "matmul", "matmul": "matmul", "linear": "matmul",
    "index_select": "gather/scatter", "index_add": "gather/scatter", "scatter": "gather/scatter",
    "gather": "gather/scatter", "index": "gather/scatter", "embedding": "gather/scatter",
    "softmax": "softmax", "layer_norm": "layer norm", "_foreach": "optimizer",
    "random_": "dropout", "bernoulli": "dropout", "dropout": "dropout", "threshold": "element-wise",
    "Backward": "custom backward (edge MLP)",
    "mul": "element-wise", "add": "element-wise", "sub": "element-wise", "div": "element-wise",
    "relu": "element-wise", "sigmoid": "element-wise", "exp": "element-wise", "sum": "element-wise",
    "copy_": "copy/reshape", "cat": "copy/reshape", "stack": "copy/reshape", "clone": "copy/reshape",
    "contiguous": "copy/reshape", "transpose": "copy/reshape", "view": "copy/reshape",
}
PHASES = ("fwd/aa_encoder", "fwd/temporal_encoder", "fwd/al_encoder", "fwd/global_interactor", "fwd/decoder",
          "loss", "backward", "optimizer")


def _kind(name: str) -> str:
    return next((kind for frag, kind in KINDS.items() if frag in name), "other")


def _scoped(module: torch.nn.Module, label: str) -> None:
    """Wrap `module`'s forward in a profiler range called `label`."""
    ranges: list[record_function] = []
    module.register_forward_pre_hook(lambda *_: ranges.append(record_function(label).__enter__()))
    module.register_forward_hook(lambda *_: ranges.pop().__exit__(None, None, None))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="hivt-64")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--top", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    from fltp_flower.models.hivt import HiVT, targets_in_agent_frame
    from fltp_flower.models.losses import hivt_loss
    from fltp_flower.models.optim import decay_groups

    torch.manual_seed(0)
    batch = make_synthetic_batch()
    model = HiVT.from_preset(args.model).train()
    for name in ("aa_encoder", "temporal_encoder", "al_encoder"):
        _scoped(getattr(model.local_encoder, name), f"fwd/{name}")
    _scoped(model.global_interactor, "fwd/global_interactor")
    _scoped(model.decoder, "fwd/decoder")
    optimizer = torch.optim.AdamW(decay_groups(model, 1e-4), lr=5e-4)
    y_agent, reg_mask = targets_in_agent_frame(batch), ~batch["padding_mask"][:, HIST:]

    def step() -> None:
        y_hat, pi = model(batch)
        with record_function("loss"):
            loss = hivt_loss(y_hat, pi, y_agent, reg_mask)[0]
        optimizer.zero_grad(set_to_none=True)
        with record_function("backward"):
            loss.backward()
        with record_function("optimizer"):
            optimizer.step()

    step()  # warm-up
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.steps):
            step()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)  # µs, every op once
    print(f"{args.model}, {args.threads} thread(s), {args.steps} profiled steps: "
          f"{total / 1e6 / args.steps:.2f} CPU-s per step (profiled)")
    by_key = {e.key: e for e in events}
    print("\nphase                      CPU-s/step   share")
    for phase in PHASES:
        if phase in by_key:
            t = by_key[phase].cpu_time_total
            print(f"{phase:<26}{t / 1e6 / args.steps:>11.3f}{100 * t / total:>7.1f} %")
    kinds: dict[str, float] = defaultdict(float)
    ops = [e for e in events if e.key not in PHASES and not e.key.startswith("autograd::")]
    for e in ops:
        kinds[_kind(e.key)] += e.self_cpu_time_total
    print("\noperator kind (self CPU)   CPU-s/step   share")
    for kind, t in sorted(kinds.items(), key=lambda kv: -kv[1]):
        print(f"{kind:<26}{t / 1e6 / args.steps:>11.3f}{100 * t / total:>7.1f} %")
    print(f"\ntop {args.top} operators (self CPU)          calls/step  CPU-s/step   share")
    for e in sorted(ops, key=lambda e: -e.self_cpu_time_total)[:args.top]:
        print(f"{e.key[:40]:<40}{e.count / args.steps:>10.0f}{e.self_cpu_time_total / 1e6 / args.steps:>11.3f}"
              f"{100 * e.self_cpu_time_total / total:>7.1f} %")


if __name__ == "__main__":
    main()
