"""How server time and memory grow with the number of simulated clients C (issue 12's scale table).

    python benchmarks/bench_scale.py [--clients 10,100,1000] [--strategies fltp-dr,fltp] [--rounds 2]
                                     [--staleness 0] [--in-flight 0] [--data synthetic:scale] [--work DIR]

Each (C, strategy, max-staleness) is one real `flwr run` in the simulation engine (C SuperNodes, 1 CPU each,
IID partition of `--data`, f1 = 0.1 so k1 = C/10 and FLTP-DR's ν = ⌊k1/2⌋, E = 1, HiVT-64, no central evaluation after round 0 except
the last round) on free local SuperLink ports. While it runs, the peak resident memory (VmHWM) of every process
under its Flower home is sampled. Printed per run, over rounds 1..R (the round log's /fl/round/timing):
  round s        mean wall time of a round (deploy/round_latency.py: from the round log's log times)
  server s (%)   selection + aggregation + checkpoint + round log, and its share of the round
  eval s         the central evaluation on the validation set (last round only; not server overhead)
  query s (%)    the values exchange (FLTP-DR: every client's loss) and its share
  queried        clients asked per round
  minFDE         the final global model's on the validation set (what max-staleness may cost)
  flight         the run's `max-in-flight` (0 = auto: 2 per CPU in simulation; -1 = all C messages at once)
  peak MB        the simulation process (ServerApp + Flower's engine), the largest and the sum of the ClientApp
                 actors, the SuperLink
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Self

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "deploy")]

from round_latency import round_latency

from fltp_flower.flower_processes import (
    flower_env,
    processes_with_home,
    run_simulation,
    simulation_command,
)
from fltp_flower.recording.mcap_log import read_log
from fltp_flower.strategies.selectors.base import num_selected

BIN = Path(sys.executable).parent
F1 = 0.1
SERVER_KEYS = ("select_s", "aggregate_s", "checkpoint_s", "log_s")



def _role(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return "gone"
    for key, role in (("ClientAppActor", "actor"), ("flower-superlink", "superlink"),
                      ("flwr-simulation", "simulation"), ("raylet", "ray"), ("gcs_server", "ray")):
        if key in cmd:
            return role
    return "other"


def _peak_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


class MemorySampler:
    """Peak RSS (kB) per process of one Flower home, sampled every `every` s until stopped."""

    def __init__(self, home: Path, every: float = 0.5) -> None:
        self.home, self.every = home, every
        self.peak: dict[int, tuple[str, int]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.every):
            for pid in processes_with_home(self.home):
                kb = _peak_kb(pid)
                role = _role(pid)
                if kb and role != "gone":
                    self.peak[pid] = (role, max(kb, self.peak.get(pid, ("", 0))[1]))

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def by_role(self) -> dict[str, list[int]]:
        out: dict[str, list[int]] = defaultdict(list)
        for role, kb in self.peak.values():
            out[role].append(kb)
        return out


def run_one(work: Path, data: str, clients: int, strategy: str, rounds: int, staleness: int,
            in_flight: int = 0) -> dict:
    name = f"c{clients}-{strategy}-s{staleness}-f{in_flight}"
    home, out = work / f"home-{name}", work / f"runs-{name}"
    nu = num_selected(F1, clients) // 2  # ν = ⌊k1/2⌋: half by complexity, the rest by the loss query
    cfg = {"data": data, "alpha": 0.0, "strategy": strategy, "f1": F1, "nu": nu,
           "local-epochs": 1, "batch-size": 32, "num-server-rounds": rounds, "eval-interval": rounds,
           "val-size": 60, "record-scenes": 0, "max-staleness": staleness, "max-in-flight": in_flight,
           "round-timeout": 3600.0,
           "output-dir": str(out)}
    cmd = simulation_command(REPO, cfg, clients)
    t0 = time.monotonic()
    with MemorySampler(home) as mem:
        run = run_simulation(cmd, flower_env(home), out, timeout_s=6 * 3600)
    return {"name": name, "clients": clients, "strategy": strategy, "staleness": staleness, "in_flight": in_flight,
            **figures(run / "rounds.mcap", mem.by_role()), "wall_s": time.monotonic() - t0}


def figures(log_path: Path, roles: dict[str, list[int]] | None = None) -> dict:
    """The row of one run from its round log (and the peak kB per process role, when sampled)."""
    log = read_log(log_path)
    rows = [m for m in log["/fl/round/timing"] if m["round"] > 0]
    queried = [len(m["queried"]) for m in log["/fl/round/candidates"] if m["round"] > 0]
    server = sum(sum(t.get(k, 0.0) for k in SERVER_KEYS) for t in rows) / len(rows)
    query = sum(t.get("query_s", 0.0) for t in rows) / len(rows)
    evaluation = sum(t.get("eval_s", 0.0) for t in rows) / len(rows)
    latency = round_latency(log_path)  # from the log times: everything in the round
    mb = {r: [kb / 1024 for kb in v] for r, v in (roles or {}).items()}
    return {"round_s": float(latency["mean_total_s"]), "setup_s": float(latency["setup_s"]), "server_s": server,
            "eval_s": evaluation, "query_s": query, "min_fde": float(log["/fl/round/eval"][-1]["metrics"]["minFDE"]), "queried": sum(queried) / max(len(queried), 1),
            "sim_mb": max(mb.get("simulation", [0])), "actor_max_mb": max(mb.get("actor", [0])),
            "actors_mb": sum(mb.get("actor", [0])), "superlink_mb": max(mb.get("superlink", [0])), "log": str(log_path)}


HEADER = (f"{'C':>6} {'strategy':<9}{'stale':>6}{'flight':>7}{'setup s':>9}{'round s':>9}{'server s':>10}{'(%)':>7}{'eval s':>8}{'query s':>9}"
          f"{'(%)':>7}{'queried':>9}{'minFDE':>8}{'sim MB':>8}{'actor MB':>10}{'actors MB':>11}{'link MB':>9}")


def row(r: dict) -> str:
    return (f"{r['clients']:>6} {r['strategy']:<9}{r['staleness']:>6}{r.get('in_flight', 0):>7}{r['setup_s']:>9.1f}{r['round_s']:>9.1f}"
            f"{r['server_s']:>10.2f}{100 * r['server_s'] / r['round_s']:>6.1f}%{r.get('eval_s', 0.0):>8.2f}{r['query_s']:>9.1f}"
            f"{100 * r['query_s'] / r['round_s']:>6.1f}%{r['queried']:>9.0f}{r.get('min_fde', float('nan')):>8.3f}{r['sim_mb']:>8.0f}{r['actor_max_mb']:>10.0f}"
            f"{r['actors_mb']:>11.0f}{r['superlink_mb']:>9.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", default="10,100,1000")
    parser.add_argument("--strategies", default="fltp-dr,fltp")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--staleness", default="0", help="max-staleness values for fltp-dr, e.g. 0,3")
    parser.add_argument("--in-flight", default="0", help="max-in-flight values, e.g. -1,0 (-1: all at once)")
    parser.add_argument("--data", default="synthetic:scale")
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="fltp-scale-"))
    work.mkdir(parents=True, exist_ok=True)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # so `finally` stops the run's processes
    print(f"{args.data}, IID, f1 = {F1}, E = 1, HiVT-64, rounds 1..{args.rounds}; scratch {work}")
    print(HEADER, flush=True)
    for clients in (int(c) for c in args.clients.split(",")):
        for strategy in args.strategies.split(","):
            for staleness in ([int(s) for s in args.staleness.split(",")] if strategy == "fltp-dr" else [0]):
                for in_flight in (int(f) for f in args.in_flight.split(",")):
                    r = run_one(work, args.data, clients, strategy, args.rounds, staleness, in_flight)
                    print(row(r), f"  (wall {r['wall_s']:.0f} s; {r['log']})", flush=True)


if __name__ == "__main__":
    main()
