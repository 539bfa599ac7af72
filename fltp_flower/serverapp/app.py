"""fltp-flower ServerApp: builds the strategy from the run config, runs the complexity protocol and the rounds,
evaluates the global model on the fixed mixed validation set, and writes everything under one run folder."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch
from flwr.app import ArrayRecord, Context
from flwr.serverapp import Grid, ServerApp

from fltp_flower import __version__
from fltp_flower.config import RunConfig, runs_home
from fltp_flower.recording.mcap_log import RoundLog
from fltp_flower.serverapp.run import RunState, build_selector, evaluation_set, save_round
from fltp_flower.strategies.fltp import FLTPStrategy, TooFewClientsError

app = ServerApp()


def output_dir(cfg: RunConfig, run_id: int) -> Path:
    """`<output-dir>/<run-id>` (default parent: runs_home())."""
    parent = Path(cfg.output_dir).expanduser() if cfg.output_dir else runs_home()
    return parent / f"{time.strftime('%Y%m%d-%H%M%S')}-{cfg.strategy}-{run_id}"


@app.main()
def main(grid: Grid, context: Context) -> None:
    """Run FLTP / FLTP-NLL / FLTP-AU / FLTP-DR (or a baseline) as the run config says."""
    cfg = RunConfig.from_flower(dict(context.run_config))
    out = output_dir(cfg, context.run_id)
    out.mkdir(parents=True, exist_ok=True)
    print(f"[fltp] run {context.run_id}: outputs in {out}", flush=True)
    num_clients = len(list(grid.get_node_ids()))
    state = RunState.create(cfg, num_clients)
    (out / "config.json").write_text(json.dumps({"run-config": dict(context.run_config),
                                                 "num-clients": num_clients}, indent=2, default=str))
    val = evaluation_set(state)
    with RoundLog(out / "rounds.mcap", metadata={"strategy": cfg.strategy, "model": cfg.model, "seed": cfg.seed,
                                                 "run-id": context.run_id}) as round_log:
        versions = {"fltp-flower": __version__, "torch": torch.__version__, "python": sys.version.split()[0]}
        round_log.log("/fl/run", {"config": dict(context.run_config), "versions": versions, "seed": cfg.seed})
        strategy = FLTPStrategy(
            build_selector(cfg, num_clients), seed=cfg.seed, round_log=round_log, query_timeout=cfg.round_timeout,
            train_config={}, min_clients=1,
        )
        model = state.family.build(dropout=cfg.dropout)
        try:
            result = strategy.start(
                grid, ArrayRecord(model.state_dict()), num_rounds=cfg.num_server_rounds,
                round_end=lambda r, arrays, s: save_round(r, arrays, s, state, val, round_log, out),
            )
        except TooFewClientsError as exc:
            print(f"[fltp] stopped: {exc}. Outputs of the finished rounds are in {out}", flush=True)
            return
    torch.save(result.arrays.to_torch_state_dict(), out / "final_model.pt")
    print(f"[fltp] finished {cfg.num_server_rounds} rounds; round log {out / 'rounds.mcap'}, "
          f"final model {out / 'final_model.pt'}, best model {out / 'best_model.pt'}", flush=True)
