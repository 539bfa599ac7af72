"""Server-side pieces of a run: the selector from the run config, the validation set, the per-round hook
(central evaluation, round log, checkpoints)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flwr.app import ArrayRecord

from fltp_flower.central import read_checkpoint_file, save_atomic
from fltp_flower.config import RunConfig
from fltp_flower.corpus import Corpus, ensure_manifest, open_corpus, validation_samples
from fltp_flower.data.errors import DataError
from fltp_flower.data.manifest import Manifest, read_manifest
from fltp_flower.evaluation import constant_velocity_metrics
from fltp_flower.models.registry import ModelFamily, model_family
from fltp_flower.recording.mcap_log import RoundLog
from fltp_flower.recording.rerun_log import RerunRecorder, record_round
from fltp_flower.strategies.selectors import BaseSelector, make_selector
from fltp_flower.training import evaluate

# Which constructor parameters each selector takes from the run config.
_PARAMS: dict[str, tuple[str, ...]] = {
    "fltp": (), "random": (), "fltp-nll": ("f2",), "fltp-au": ("f2",), "fltp-dr": ("nu", "max_staleness"),
    "fltp-dr-prob": ("nu", "max_staleness"), "high-loss": ("max_staleness",), "high-rank-random": ("nu",),
    "power-of-choice": ("d",), "oort": (),
}


def build_selector(cfg: RunConfig, num_clients: int) -> BaseSelector:
    """The policy named by `cfg.strategy`, with k1 = max(1, ⌊f1·C⌋) (and k2 from f2 where it is used)."""
    if cfg.strategy not in _PARAMS:
        raise ValueError(f"unknown strategy {cfg.strategy!r}; choose one of {sorted(_PARAMS)}")
    wanted = _PARAMS[cfg.strategy]
    params: dict[str, Any] = {}
    if "nu" in wanted:
        params["nu"] = cfg.nu
    if "max_staleness" in wanted and cfg.max_staleness > 0:
        params["max_staleness"] = cfg.max_staleness
    if "d" in wanted:
        params["d"] = max(1, math.floor(cfg.f2 * num_clients + 1e-9))
    return make_selector(cfg.strategy, num_clients=num_clients, f1=cfg.f1,
                         f2=cfg.f2 if "f2" in wanted else None, **params)


@dataclass
class RunState:
    """What the server holds for a run: config, data, model family, best score so far."""

    cfg: RunConfig
    corpus: Corpus
    manifest: Manifest
    family: ModelFamily
    best_minfde: float = math.inf
    recorder: RerunRecorder | None = None  # the run's .rrd (predicted vs ground-truth trajectories)

    @classmethod
    def create(cls, cfg: RunConfig, num_clients: int) -> RunState:
        if cfg.manifest:
            manifest = read_manifest(cfg.manifest)
            corpus = open_corpus(manifest.source.root)
        else:
            corpus = open_corpus(cfg.data, progress=True)
            manifest = ensure_manifest(corpus, num_clients, cfg.alpha, cfg.seed, cfg.val_size, cfg.mixture_tuple(),
                                       cfg.mixture_scenes())
        return cls(cfg, corpus, manifest, model_family(cfg.model))


def evaluation_set(state: RunState, family: ModelFamily | None = None) -> tuple[list[dict], list[str]]:
    """The fixed mixed validation samples (of `family`, default the run's) and their strata (E/M/H), in a
    fixed order."""
    ids, strata = [], []
    for stratum in ("E", "M", "H"):
        for seq_id in state.manifest.validation.get(stratum, []):
            ids.append(seq_id)
            strata.append(stratum)
    return validation_samples(state.corpus, family or state.family, ids, strata)


CV_METRICS = ("minADE", "minFDE", "MR")  # what the round-0 evaluation records of constant velocity


def constant_velocity(state: RunState, val: tuple[list[dict], list[str]]) -> dict[str, float]:
    """`cv/<metric>` and `cv/<metric>/<stratum>` of the constant-velocity baseline on the run's validation
    scenes (for an HPNet run, the same scenes featurised for HiVT, whose fields it reads)."""
    if not state.family.name.startswith("hivt"):
        val = evaluation_set(state, model_family("hivt-64"))
    metrics = constant_velocity_metrics(*val)
    return {f"cv/{k}": v for k, v in metrics.items() if k.partition("/")[0] in CV_METRICS}


def save_round(server_round: int, arrays: ArrayRecord, strategy: Any, state: RunState,
               val: tuple[list[dict], list[str]], round_log: RoundLog, out: Path) -> None:
    """After a round: central evaluation (every eval-interval rounds and the last), best/last checkpoints
    with the strategy's state (atomic), and a flushed round log."""
    cfg = state.cfg
    last = server_round == cfg.num_server_rounds
    start, eval_s = time.perf_counter(), 0.0
    if server_round == 0 or server_round % max(cfg.eval_interval, 1) == 0 or last:
        model = state.family.build(dropout=0.0)
        model.load_state_dict(arrays.to_torch_state_dict())
        metrics = evaluate(state.family, model, val[0], cfg.batch_size, val[1])
        cv = constant_velocity(state, val) if server_round == 0 else {}  # the baseline, once per run
        round_log.log("/fl/round/eval", {"round": server_round, "metrics": {**metrics, **cv}})
        record_round(state.recorder, state.family, model, val[0], server_round, metrics=metrics,
                     rules=getattr(strategy, "last_rules", None) if server_round > 0 else None)
        line = " ".join(f"{k}={metrics[k]:.3f}" for k in ("minADE", "minFDE", "MR", "NLL"))
        if cv:
            line += " (constant velocity: " + " ".join(f"{k}={cv['cv/' + k]:.3f}" for k in CV_METRICS) + ")"
        print(f"[fltp] round {server_round}: {line}", flush=True)
        if server_round > 0 and metrics["minFDE"] < state.best_minfde:
            state.best_minfde = metrics["minFDE"]
            save_atomic({"model": model.state_dict(), "model_name": cfg.model, "round": server_round},
                        out / "best_model.pt")
        eval_s = time.perf_counter() - start  # central evaluation, recording, best checkpoint
    round_log.flush()  # the round's records reach the disk before its checkpoint does: a resume never lacks them
    start = time.perf_counter()
    save_atomic({"round": server_round, "arrays": arrays.to_torch_state_dict(), "strategy": strategy.state_dict(),
                 "best_minFDE": state.best_minfde}, out / "checkpoint.pt")
    timing = {**getattr(strategy, "timing", {}), "eval_s": eval_s, "checkpoint_s": time.perf_counter() - start}
    round_log.log("/fl/round/timing", {"round": server_round, **timing, "log_s": round_log.busy_since_last()})
    round_log.flush()


CHECKPOINT_KEYS = ("round", "arrays", "strategy", "best_minFDE")


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A run's `checkpoint.pt` (what `save_round` writes); DataError naming the file when it is missing, empty,
    unreadable (truncated, random bytes) or not such a checkpoint."""
    path = Path(path)
    state = read_checkpoint_file(path)
    if not isinstance(state, dict) or any(k not in state for k in CHECKPOINT_KEYS):
        raise DataError(path, f"not a run checkpoint (needs {', '.join(CHECKPOINT_KEYS)})")
    if not isinstance(state["round"], int) or state["round"] < 0:
        raise DataError(path, f"bad round {state['round']!r}")
    return state
