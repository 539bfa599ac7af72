"""How much training a run did, what it cost per scene-pass, and how far it got after each evaluated round.

    python benchmarks/training_work.py experiments/composition/small/fedavg/seed*.mcap

From committed round logs only (no training): per evaluated round, the training scene-passes so far
(Σ K_c × `local-epochs` over `/fl/round/train`), minFDE and the constant-velocity minFDE of round 0; per run, the
training phase's seconds (`/fl/round/timing`) over all its passes. The figures of docs/preregistration.md §4.
"""

from __future__ import annotations

import argparse

import numpy as np

from viz.load import load_run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs="+", help="round logs (.mcap) or run folders")
    for path in parser.parse_args().logs:
        run = load_run(path)
        epochs = int(run.config.get("local-epochs", 1))
        per_round = (run.train.groupby("round")["num_examples"].sum() * epochs).sort_index()
        passes = per_round.cumsum()
        cv = float(run.eval.loc[run.eval["round"] == 0, "cv/minFDE"].iloc[0])
        curve = ", ".join(f"r{int(r)}: {int(passes.get(r, 0))} passes -> {fde:.2f} m"
                          for r, fde in zip(run.eval["round"], run.eval["minFDE"], strict=True))
        train_s = float(np.nansum(run.timing["train_s"])) if "train_s" in run.timing else float("nan")
        total = int(passes.iloc[-1]) if len(passes) else 0
        print(f"{path}: E = {epochs}; minFDE {curve} (CV {cv:.2f} m); {total} passes in {train_s:.0f} s of "
              f"training = {train_s / max(total, 1):.3f} s a pass")


if __name__ == "__main__":
    main()
