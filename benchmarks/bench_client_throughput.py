"""Scenes per second of a client's two jobs: local training and the loss query (FLTP-DR, High Loss, NLL / AU).

    python benchmarks/bench_client_throughput.py [--data synthetic:medium] [--scenes 96] [--threads 1]
        [--models hivt-64,hpnet-small] [--query-batches 32,96] [--reps 3]

On the first `--scenes` training scenes of `--data` (the studies' city), per model preset:
  - train: one epoch of `train_local` (forward, loss, backward, AdamW) at batch 32;
  - query: `selection_values` (eval mode, no autograd) at each batch size: loss and prediction from one forward
    pass, as the ClientApp does it now;
  - query, two passes: the same values with `family.loss` and `family.predict_target` each running the model (the
    loss query before it shared its forward), at batch 32, measured alternately with the one-pass query in the
    same process, so the ratio holds on a loaded machine; its loss must equal the one-pass loss exactly.
Prints scenes/s from process CPU time (and wall time), the best of `--reps` repetitions.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from functools import partial

import torch

from fltp_flower.corpus import metadata, open_corpus, samples
from fltp_flower.models.metrics import MetricSums
from fltp_flower.models.registry import ModelFamily, model_family
from fltp_flower.training import TrainConfig, selection_values, train_local


def two_pass_values(family: ModelFamily, model: torch.nn.Module, data: list[dict], batch_size: int) -> float:
    """The mean loss of the loss query with a forward pass for the loss and another for the prediction."""
    model.eval()
    sums, total, count = MetricSums(), 0.0, 0
    with torch.no_grad():
        for start in range(0, len(data), batch_size):
            batch = family.collate(data[start : start + batch_size])
            pred = family.predict_target(model, batch)
            sums.update(pred.loc, pred.scale, pred.prob, pred.y, pred.valid)
            n = int(batch["num_graphs"])
            total += float(family.loss(model, batch)) * n
            count += n
    sums.compute()
    return total / count


def best_time(fn: Callable[[], object], reps: int) -> tuple[float, float, object]:
    """(best process CPU s, best wall s, last result) over `reps` calls."""
    cpu, wall, out = float("inf"), float("inf"), None
    for _ in range(reps):
        c0, w0 = time.process_time(), time.perf_counter()
        out = fn()
        cpu, wall = min(cpu, time.process_time() - c0), min(wall, time.perf_counter() - w0)
    return cpu, wall, out


def bench_model(name: str, corpus: object, ids: list[str], reps: int, query_batches: list[int]) -> None:
    """Print the training and loss-query rows of one model preset."""
    family = model_family(name)
    data = samples(corpus, family, ids, "train")
    torch.manual_seed(0)
    model = family.build(dropout=0.1)
    cfg = TrainConfig(epochs=1, batch_size=32, lr=3e-3)
    cpu, wall, _ = best_time(partial(train_local, family, model, data, cfg, seed=0), reps)
    print(f"{name:<12}{'train (1 epoch)':<24}{32:>6}{len(data) / cpu:>16.1f}{len(data) / wall:>17.1f}")
    one = two = (float("inf"), float("inf"))
    loss_one = loss_two = None
    for _ in range(reps):  # alternate, so that load changes hit both alike
        c, w, values = best_time(partial(selection_values, family, model, data, 32), 1)
        one, loss_one = (min(one[0], c), min(one[1], w)), values["loss"]
        c, w, loss_two = best_time(partial(two_pass_values, family, model, data, 32), 1)
        two = (min(two[0], c), min(two[1], w))
    print(f"{name:<12}{'query, two passes':<24}{32:>6}{len(data) / two[0]:>16.1f}{len(data) / two[1]:>17.1f}")
    print(f"{name:<12}{'query, one pass':<24}{32:>6}{len(data) / one[0]:>16.1f}{len(data) / one[1]:>17.1f}"
          f"   {two[0] / one[0]:.2f}x the two-pass query (CPU); same loss: {loss_one == loss_two}")
    for size in query_batches:
        if size != 32:
            cpu, wall, _ = best_time(partial(selection_values, family, model, data, size), reps)
            print(f"{name:<12}{'query, one pass':<24}{size:>6}{len(data) / cpu:>16.1f}{len(data) / wall:>17.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="synthetic:medium")
    ap.add_argument("--scenes", type=int, default=96)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--models", default="hivt-64,hpnet-small")
    ap.add_argument("--query-batches", default="32,96")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    corpus = open_corpus(args.data)
    meta = metadata(corpus)
    ids = meta[meta["split"] == "train"]["seq_id"].tolist()[: args.scenes]
    if not ids:
        ap.error(f"--scenes {args.scenes} selects no training scene of {args.data}")
    print(f"{args.data}: {len(ids)} training scenes, {args.threads} thread(s), best of {args.reps}")
    print(f"{'model':<12}{'job':<24}{'batch':>6}{'scenes/s (CPU)':>16}{'scenes/s (wall)':>17}")
    for name in args.models.split(","):
        bench_model(name, corpus, ids, args.reps, [int(b) for b in args.query_batches.split(",")])


if __name__ == "__main__":
    main()
