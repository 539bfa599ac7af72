"""Real round logs written with RoundLog: two strategies × two seeds, five rounds, four clients."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fltp_flower.recording.mcap_log import RoundLog

STRATEGIES = ("fltp-dr", "random")
SEEDS = (0, 1)
ROUNDS = 5
CLIENTS = {0: (40, 0.2), 1: (10, 0.5), 2: (25, 0.8), 3: (60, 0.4)}  # id -> (num_examples, kappa_mean)


def eval_value(strategy: str, seed: int, rnd: int, metric: str) -> float:
    """The value a fake run logs (distinct for every argument)."""
    base = {"minADE": 3.0, "minFDE": 6.0, "MR": 0.9, "NLL": 5.0}[metric]
    return base / (1 + rnd) + 0.1 * seed + (0.5 if strategy == "random" else 0.0)


def selected_clients(strategy: str, seed: int, rnd: int) -> dict[int, str]:
    if strategy == "random":
        return {int(c): "random" for c in np.random.default_rng(seed * 100 + rnd).choice(4, 2, replace=False)}
    return {2: "complexity", 1 if rnd % 2 else 3: "loss"}


def queried(strategy: str, rnd: int) -> list[int]:
    """The clients a fake run asks for their loss in round `rnd` (all on odd rounds, none on even rounds, as
    FLTP-NLL between its query rounds; none for random)."""
    return list(CLIENTS) if strategy != "random" and rnd % 2 else []


def timing(strategy: str, rnd: int) -> dict[str, float]:
    """The phase seconds a fake run logs for round `rnd` (round 0: evaluation only; `query_s` only in a round
    that queried)."""
    if rnd == 0:
        return {"eval_s": 0.25, "log_s": 0.125}
    query = {"query_s": 1.5 * rnd} if queried(strategy, rnd) else {}
    return {**query, "select_s": 0.125, "train_s": 2.0 + rnd, "aggregate_s": 0.25, "eval_s": 0.5, "log_s": 0.125}


def write_run(
    folder: Path, strategy: str, seed: int, alpha: float = 0.5, rounds: int = ROUNDS, extra: dict | None = None
) -> Path:
    """A fake run's folder; `extra`: further run-config keys to log."""
    folder.mkdir(parents=True)
    config = {
        "strategy": strategy,
        "alpha": alpha,
        "seed": seed,
        "num-server-rounds": rounds,
        "model": "hivt-64",
        "output-dir": str(folder),
        **(extra or {}),
    }
    with RoundLog(folder / "rounds.mcap", metadata={"strategy": strategy, "seed": seed}) as log:
        log.log("/fl/run", {"config": config, "versions": {}, "seed": seed})
        log.log(
            "/fl/clients",
            {
                "clients": [
                    {"id": c, "num_examples": n, "kappa_mean": k, "city": "A"}
                    for c, (n, k) in CLIENTS.items()
                ]
            },
        )
        for rnd in range(rounds + 1):
            if rnd > 0:
                rules = selected_clients(strategy, seed, rnd)
                log.log(
                    "/fl/round/candidates",
                    {
                        "round": rnd,
                        "pool": list(CLIENTS),
                        "queried": queried(strategy, rnd),
                        "value_name": "loss",
                        "values": [
                            {"id": c, "value": 1.0 + c / 10, "num_examples": n}
                            for c, (n, _) in CLIENTS.items()
                        ],
                    },
                )
                log.log(
                    "/fl/round/selection",
                    {
                        "round": rnd,
                        "strategy": strategy,
                        "selected": sorted(rules),
                        "rules": [{"id": c, "rule": r} for c, r in sorted(rules.items())],
                    },
                )
                log.log(
                    "/fl/round/train",
                    {
                        "round": rnd,
                        "clients": [
                            {"id": c, "loss": 2.0 / rnd + c, "num_examples": CLIENTS[c][0], "duration_s": 0.5}
                            for c in sorted(rules)
                        ],
                    },
                )
            metrics = {m: eval_value(strategy, seed, rnd, m) for m in ("minADE", "minFDE", "MR", "NLL")}
            metrics["minADE/E"] = metrics["minADE"] / 2
            log.log("/fl/round/eval", {"round": rnd, "metrics": metrics})
            log.log("/fl/round/timing", {"round": rnd, **timing(strategy, rnd)})
            log.flush()
    return folder
