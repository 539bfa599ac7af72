"""Per-round wall time of the same FLTP-DR work simulated and deployed over loopback, side by side in one run.

Usage: python benchmarks/deploy_vs_sim.py [--rounds 3] [--nodes 3] [--modes sim,warm,cold] [--local-epochs 1]
                                          [--work DIR]

The work (issue 12): FLTP-DR (two exchanges a round: loss query, training) on `synthetic:tiny`, N clients that
all train (f1 = 1), HiVT-64. Modes, run one after the other:
  sim   `flwr run .` in the simulation engine, N SuperNodes with 1 CPU each (a local SuperLink on free ports)
  warm  deploy/up.sh: SuperLink + N SuperNodes, TLS + SuperNode authentication, the warm ClientApp process
  cold  the same with `--cold`: Flower's default fresh `flwr-clientapp` process per message
Prints per mode the set-up (complexity protocol + round-0 evaluation) and the mean query / train / round times
(deploy/round_latency.py, from each run's round log), and each deployed mode's mean round over the simulated one.
Every process it starts is stopped by PID (deploy/down.sh; the simulation's by its Flower home). Run it on an
idle machine: other jobs inflate the deployed modes (more processes) more than the simulated one.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "deploy")]

from round_latency import round_latency

from fltp_flower.flower_processes import (
    flower_env,
    run_config_arg,
    run_simulation,
    simulation_command,
)

BIN = Path(sys.executable).parent


def work_config(rounds: int, epochs: int, out: Path) -> dict[str, object]:
    return {"strategy": "fltp-dr", "data": "synthetic:tiny", "model": "hivt-64", "val-size": 18, "batch-size": 16,
            "num-server-rounds": rounds, "f1": 1.0, "nu": 1, "round-timeout": 900.0, "record-scenes": 0,
            "local-epochs": epochs, "output-dir": str(out)}


def _env(home: Path) -> dict[str, str]:
    """A deployed mode's environment (deploy/*.sh start the Flower binaries of FLWR_BIN_DIR)."""
    return {**flower_env(home, own_superlink=False), "FLWR_BIN_DIR": str(BIN)}


def _log(out: Path) -> Path:
    logs = sorted(out.glob("*/rounds.mcap"))
    if not logs:
        raise SystemExit(f"no round log under {out}: the run failed (see its output above)")
    return logs[-1]


def run_sim(work: Path, rounds: int, epochs: int, nodes: int) -> Path:
    home, out = work / "sim-home", work / "runs-sim"
    cmd = simulation_command(REPO, work_config(rounds, epochs, out), nodes)
    return run_simulation(cmd, flower_env(home), out, timeout_s=3600) / "rounds.mcap"


def run_deployed(work: Path, rounds: int, epochs: int, nodes: int, cold: bool) -> Path:
    name = "cold" if cold else "warm"
    dep, out = work / f"deploy-{name}", work / f"runs-{name}"
    env = _env(dep / "home-cli")
    up = [str(REPO / "deploy" / "up.sh"), "-w", str(dep), "-n", str(nodes), "--wait", "240"] + (["--cold"] if cold else [])
    try:
        subprocess.run(up, env=env, check=True, stdout=subprocess.DEVNULL, timeout=600)
        cmd = [str(BIN / "flwr"), "run", str(REPO), "fltp-loopback", "--stream", "--run-config",
               run_config_arg(work_config(rounds, epochs, out))]
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, timeout=3600)
        deadline = time.monotonic() + 120  # the ServerApp writes its last outputs after the stream ends
        while time.monotonic() < deadline and not list(out.glob("*/final_model.pt")):
            time.sleep(1)
    finally:
        subprocess.run([str(REPO / "deploy" / "down.sh"), "-w", str(dep)], env=env, check=False,
                       stdout=subprocess.DEVNULL)
    return _log(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--nodes", type=int, default=3)
    parser.add_argument("--modes", default="sim,warm,cold")
    parser.add_argument("--local-epochs", type=int, default=1, help="E: more local work per round")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    args = parser.parse_args()
    modes = [m for m in args.modes.split(",") if m]
    if unknown := set(modes) - {"sim", "warm", "cold"}:
        parser.error(f"unknown mode(s) {sorted(unknown)}")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # so `finally` stops what a mode started
    work = args.work or Path(tempfile.mkdtemp(prefix="fltp-deploy-vs-sim-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"work: FLTP-DR, synthetic:tiny, {args.nodes} clients, f1=1, HiVT-64, E={args.local_epochs}, "
          f"{args.rounds} rounds; scratch {work}")
    figures: dict[str, dict] = {}
    for mode in modes:
        t0 = time.monotonic()
        log = run_sim(work, args.rounds, args.local_epochs, args.nodes) if mode == "sim" else \
            run_deployed(work, args.rounds, args.local_epochs, args.nodes, cold=mode == "cold")
        figures[mode] = {**round_latency(log), "wall_s": time.monotonic() - t0, "log": str(log)}
    print(f"{'mode':<6}{'setup s':>9}{'query s':>9}{'train s':>9}{'round s':>9}{'vs sim':>8}{'whole run s':>13}")
    for mode, f in figures.items():
        rounds = list(f["rounds"].values())
        query = sum(r["query_s"] for r in rounds) / len(rounds)
        train = sum(r["train_s"] for r in rounds) / len(rounds)
        ratio = f"{f['mean_total_s'] / figures['sim']['mean_total_s']:.2f}x" if "sim" in figures else "-"
        print(f"{mode:<6}{f['setup_s']:>9.1f}{query:>9.1f}{train:>9.1f}{f['mean_total_s']:>9.1f}{ratio:>8}"
              f"{f['wall_s']:>13.0f}")
    for mode, f in figures.items():
        print(f"{mode}: {f['log']}")


if __name__ == "__main__":
    main()
