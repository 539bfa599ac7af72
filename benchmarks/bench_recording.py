"""Cost of the Rerun recording per round, against the server's round work without it; MB per scene per round.

    OMP_NUM_THREADS=1 python benchmarks/bench_recording.py [--scenes 6] [--rounds 10] [--model hivt-64]

"Round without recording" = what `save_round` already does every round: the central evaluation of the
global model on the validation set (val-size scenes), plus one client's local epoch on `--train` scenes as
a reference for the (much larger) client side. "Recording" = `record_round` for N scenes (predict in eval
mode, log modes / ellipses / probabilities / metrics / selection, flush). Data: synthetic:tiny generated under
$FLTP_DATA_HOME (a temp folder by default).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=6)
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--model", default="hivt-64")
    parser.add_argument("--val-size", type=int, default=18)
    parser.add_argument("--train", type=int, default=32, help="scenes of the reference local epoch")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-recording-"))
    os.environ.setdefault("FLTP_DATA_HOME", str(tmp / "data"))

    import torch

    from fltp_flower.corpus import ensure_manifest, open_corpus, samples
    from fltp_flower.models.registry import model_family
    from fltp_flower.recording.rerun_log import open_run_recorder, record_round
    from fltp_flower.training import TrainConfig, evaluate, train_local

    torch.set_num_threads(1)
    corpus = open_corpus("synthetic:tiny")
    manifest = ensure_manifest(corpus, 3, 0.5, 0, args.val_size)
    family = model_family(args.model)
    ids = [s for st in "EMH" for s in manifest.validation[st]]
    strata = [st for st in "EMH" for _ in manifest.validation[st]]
    val = samples(corpus, family, ids, "val")
    train = samples(corpus, family, manifest.clients[0][: args.train], "train")
    model = family.build(dropout=0.0)

    eval_s, record_s = [], []
    recorder = open_run_recorder(tmp / "run", val, strata, count=args.scenes, seed=0, recording_id="bench")
    static_bytes = recorder.path.stat().st_size
    for rnd in range(args.rounds):
        t0 = time.perf_counter()
        metrics = evaluate(family, model, val, 32, strata)
        t1 = time.perf_counter()
        record_round(
            recorder, family, model, val, rnd, metrics=metrics, rules={0: "top-loss", 1: "random"}
        )
        t2 = time.perf_counter()
        eval_s.append(t1 - t0)
        record_s.append(t2 - t1)
    t3 = time.perf_counter()
    recorder.close()  # flush + compaction (once per run)
    close_s = time.perf_counter() - t3
    size = recorder.path.stat().st_size
    local = train_local(family, family.build(), train, TrainConfig(batch_size=16), seed=0).duration_s

    med_eval, med_rec = statistics.median(eval_s), statistics.median(record_s)
    print(f"model {args.model}, {len(val)} validation scenes, {args.scenes} recorded, {args.rounds} rounds")
    print(f"central evaluation per round (no recording): {med_eval * 1e3:8.1f} ms (median)")
    print(
        f"record_round per round:                      {med_rec * 1e3:8.1f} ms (median) "
        f"= {100 * med_rec / med_eval:.0f}% of the evaluation, {med_rec / args.scenes * 1e3:.1f} ms/scene"
    )
    print(
        f"one client's local epoch on {len(train)} scenes:     {local * 1e3:8.1f} ms "
        f"(recording = {100 * med_rec / (med_eval + local):.1f}% of evaluation + one epoch)"
    )
    print(f"close (once per run, compacts the file):      {close_s * 1e3:8.1f} ms")
    per = (size - static_bytes) / (args.scenes * args.rounds) / 1e6
    print(
        f".rrd: {size / 1e6:.3f} MB total, static part {static_bytes / 1e6:.3f} MB "
        f"({static_bytes / args.scenes / 1e6:.3f} MB/scene), {per:.4f} MB per scene per round"
    )


if __name__ == "__main__":
    main()
