"""fltp-flower ServerApp: builds the strategy from the run config, runs the complexity protocol and the rounds,
evaluates the global model on the fixed mixed validation set, and writes everything under one run folder.

With `resume="<run folder>"` it continues that run after its last completed round (weights, round counter,
the strategy's state and random generator), in the same folder. Otherwise the initial global model is random
(seeded), or the checkpoint `init` names (`fltp_flower.pretrained`); resume takes precedence over init."""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import fields
from pathlib import Path

import torch
from flwr.app import ArrayRecord, Context
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.exception import PrivacyBudgetExhausted

from fltp_flower import __version__
from fltp_flower.central import save_atomic
from fltp_flower.clientapp.faults import attack_plan
from fltp_flower.config import RunConfig, runs_home
from fltp_flower.data.errors import DataError
from fltp_flower.data.files import atomic_write_text
from fltp_flower.data.manifest import read_manifest
from fltp_flower.data.partition import PartitionError
from fltp_flower.pretrained import load_init
from fltp_flower.recording.mcap_log import RoundLog, copy_rounds, read_log
from fltp_flower.recording.rerun_log import open_run_recorder
from fltp_flower.report_privacy import norm_mode, report_noise
from fltp_flower.serverapp.run import RunState, evaluation_set, load_checkpoint, save_round
from fltp_flower.serverapp.summary import run_summary
from fltp_flower.strategies.fltp import TooFewClientsError
from fltp_flower.strategies.identity import NodeIdsError, load_node_ids
from fltp_flower.strategies.named import strategy_class
from fltp_flower.strategies.reports import partition_sizes, simulated
from fltp_flower.strategies.selectors.inclusion import supports_inclusion

app = ServerApp()
_RESUMABLE_DIFFERENCES = {"resume", "num-server-rounds", "output-dir"}


def output_dir(cfg: RunConfig, run_id: int) -> Path:
    """`<output-dir>/<date-time>-<strategy>-<run-id>` (default parent: runs_home())."""
    parent = Path(cfg.output_dir).expanduser() if cfg.output_dir else runs_home()
    return parent / f"{time.strftime('%Y%m%d-%H%M%S')}-{cfg.strategy}-{run_id}"


def wait_for_clients(grid: Grid, cfg: RunConfig, poll_s: float = 1.0) -> int:
    """C: `num-clients`, else the manifest's number of clients, else the nodes online now (simulation). Waits up to
    `round-timeout` seconds for that many nodes to connect (deployment: SuperNodes may come up later)."""
    expected = cfg.num_clients or (read_manifest(cfg.manifest).num_clients if cfg.manifest else 0)
    if not expected:
        return len(list(grid.get_node_ids()))
    deadline = time.monotonic() + cfg.round_timeout
    while (online := len(list(grid.get_node_ids()))) < expected and time.monotonic() < deadline:
        time.sleep(poll_s)
    if online < expected:
        print(f"[fltp] only {online} of {expected} clients connected; going on with them", flush=True)
    return expected


def resume_problem(out: Path, run_config: dict) -> str | None:
    """Why `out` cannot be resumed with `run_config` (None when it can)."""
    if not (out / "checkpoint.pt").exists() or not (out / "config.json").exists():
        return "it has no checkpoint.pt/config.json (not a run folder, or no round finished)"
    saved = json.loads((out / "config.json").read_text())["run-config"]
    defaults = {f.name.replace("_", "-"): f.default for f in fields(RunConfig)}  # keys added since that run

    def value(config: dict, key: str) -> object:
        return config.get(key, defaults.get(key))

    changed = sorted(k for k in set(saved) | set(run_config) if k not in _RESUMABLE_DIFFERENCES
                     and value(saved, k) != value(run_config, k))
    return f"the run config differs in {changed}; pass the same config plus resume" if changed else None


def resume_checkpoint(out: Path, run_config: dict) -> tuple[dict | None, str | None]:
    """The checkpoint to resume `out` from, or None and why not (checked before any round starts: a config
    that differs, a missing, torn or corrupt checkpoint.pt)."""
    problem = resume_problem(out, run_config)
    if problem:
        return None, problem
    try:
        return load_checkpoint(out / "checkpoint.pt"), None
    except DataError as exc:
        return None, str(exc)


def _open_log(out: Path, cfg: RunConfig, run_id: int, resumed_round: int) -> RoundLog:
    meta = {"strategy": cfg.strategy, "model": cfg.model, "seed": cfg.seed, "run-id": run_id}
    path = out / "rounds.mcap"
    if resumed_round < 0:
        return RoundLog(path, metadata=meta)
    # the log so far stays at `path` until the new one holds (flushed) what it keeps: a kill in between loses nothing
    fresh = out / f"rounds.resuming-{run_id}.mcap"
    log = RoundLog(fresh, metadata={**meta, "resumed-after-round": resumed_round})
    copy_rounds(path, log, resumed_round)
    os.replace(fresh, path)  # the open file follows the rename
    log.path = path
    return log


@app.main()
def main(grid: Grid, context: Context) -> None:
    """Run FLTP / FLTP-NLL / FLTP-AU / FLTP-DR (or a baseline) as the run config says."""
    run_config = dict(context.run_config)
    cfg = RunConfig.from_flower(run_config)
    try:  # a malformed mixture, mixture-size, norm, report-epsilon or attack, checked before anything is written
        cfg.mixture_tuple()
        cfg.mixture_scenes()
        norm, noise = norm_mode(cfg.norm), report_noise(cfg.report_epsilon, cfg.loss_clip)
        attack_plan(run_config)
    except ValueError as exc:
        print(f"[fltp] cannot start: {exc}", flush=True)
        return
    node_ids = None
    if cfg.node_ids:  # the operator's SuperNode key -> client id table, checked before anything is written
        try:
            if simulated(grid):
                raise NodeIdsError("node-ids needs a deployment with SuperNode authentication (simulated nodes "
                                   "have random keys)")
            node_ids = load_node_ids(cfg.node_ids)
        except NodeIdsError as exc:
            print(f"[fltp] cannot start: {exc}", flush=True)
            return
        print(f"[fltp] client ids from SuperNode keys: {len(node_ids)} in {cfg.node_ids}", flush=True)
    checkpoint, init = None, None
    if cfg.init and not cfg.resume:  # checked before anything is written or waited for
        try:
            init = load_init(cfg.init, cfg.model)
        except DataError as exc:
            print(f"[fltp] cannot start from init: {exc}", flush=True)
            return
    if cfg.resume:
        out = Path(cfg.resume).expanduser()
        checkpoint, problem = resume_checkpoint(out, run_config)
        if checkpoint is None:
            print(f"[fltp] cannot resume {out}: {problem}", flush=True)
            return
        print(f"[fltp] run {context.run_id}: resuming {out} after round {checkpoint['round']}", flush=True)
    else:
        out = output_dir(cfg, context.run_id)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "config.json", json.dumps({"run-config": run_config}, indent=2, default=str))
        print(f"[fltp] run {context.run_id}: outputs in {out}", flush=True)
    num_clients = wait_for_clients(grid, cfg)
    try:
        state = RunState.create(cfg, num_clients)
    except PartitionError as exc:  # e.g. a mixture-size the strata cannot supply
        print(f"[fltp] cannot start: {exc}", flush=True)
        return
    val = evaluation_set(state)
    if checkpoint is not None and (out / "recording.rrd").exists():  # keep the killed run's recording
        os.replace(out / "recording.rrd", out / f"recording.until-round-{checkpoint['round']}.rrd")
    state.recorder = open_run_recorder(out, *val, count=cfg.record_scenes, seed=cfg.seed, recording_id=out.name)
    torch.manual_seed(cfg.seed)  # the initial global model is a function of the seed
    model = state.family.build(dropout=cfg.dropout)
    if init is not None:
        model.load_state_dict(init)
    arrays = ArrayRecord(model.state_dict())
    with _open_log(out, cfg, context.run_id, -1 if checkpoint is None else checkpoint["round"]) as round_log:
        try:
            strategy = strategy_class(cfg.strategy).from_run_config(
                cfg, num_clients, round_log=round_log, query_timeout=cfg.round_timeout,
                max_update_norm=cfg.max_update_norm, bind_node_keys=cfg.bind_node_keys, node_ids=node_ids,
                partition_sizes=partition_sizes(state.manifest.clients) if cfg.manifest or simulated(grid) else None,
                aggregation=cfg.aggregation, max_in_flight=cfg.max_in_flight, norm=norm, report_noise=noise)
            if cfg.aggregation == "hajek" and not supports_inclusion(strategy.selector, num_clients):
                raise ValueError(f"aggregation 'hajek' needs inclusion probabilities, which {cfg.strategy} with "
                                 f"a candidate pool smaller than C does not have (docs/experiments.md)")
        except ValueError as exc:
            print(f"[fltp] cannot start: {exc}", flush=True)
            state.recorder.close()
            return
        if checkpoint is None:
            versions = {"fltp-flower": __version__, "torch": torch.__version__, "python": sys.version.split()[0]}
            round_log.log("/fl/run", {"config": run_config, "versions": versions, "seed": cfg.seed})
        else:
            strategy.load_state_dict(checkpoint["strategy"])
            strategy.start_round = checkpoint["round"] + 1
            state.best_minfde = checkpoint["best_minFDE"]
            arrays = ArrayRecord(checkpoint["arrays"])
        try:
            result = strategy.start(
                grid, arrays, num_rounds=cfg.num_server_rounds,
                round_end=lambda r, a, s: save_round(r, a, s, state, val, round_log, out),
            )
        except (TooFewClientsError, PrivacyBudgetExhausted) as exc:
            print(f"[fltp] stopped: {exc}. Outputs of the finished rounds are in {out}", flush=True)
            return
        finally:
            state.recorder.close()
    save_atomic(result.arrays.to_torch_state_dict(), out / "final_model.pt")
    print(f"[fltp] finished {cfg.num_server_rounds} rounds; round log rounds.mcap, recording recording.rrd, "
          f"final_model.pt and best_model.pt are in {out}", flush=True)
    print(run_summary(read_log(out / "rounds.mcap"), out), flush=True)
