"""Where a federated round's time goes, from a run's round log (MCAP log times; no re-run needed).

    python benchmarks/round_phases.py RUN [RUN ...]     # a run folder or its rounds.mcap

Per round r (times between the server's log records):
  query     end of round r-1 (its evaluation record, or round 0's) -> /fl/round/candidates of r: the complexity
            re-registration check, the values query (DR: every client's loss under the global model);
  select    candidates -> selection (the selector, and the Hájek replay when on);
  train     selection -> /fl/round/train: the selected clients' local training, messages and Ray scheduling;
            `client compute` is the longest client-reported training duration of the round;
  aggregate + evaluate   train -> /fl/round/eval: update validation, FedAvg, central evaluation on the
            validation set, checkpoint, recording (0 in a round that is not evaluated: its FedAvg and
            checkpoint then count in the next round's query).
Prints each round and the mean share of each phase; start-up (before the round-0 evaluation) separately.
"""

from __future__ import annotations

import argparse
import struct
from pathlib import Path

from mcap.exceptions import McapError

from fltp_flower.recording.mcap_log import iter_log

PHASES = ("query", "select", "train", "aggregate+eval")


def _complete_records(mcap: Path):
    """The log's records up to where a still-running (or killed) run's file is cut off."""
    try:
        yield from iter_log(mcap)
    except (McapError, struct.error, EOFError, ValueError):
        return


def phases(mcap: Path) -> tuple[float, dict[int, dict[str, float]]]:
    """(seconds from the first record to the round-0 evaluation, {round: {phase: seconds, "client": s}})."""
    times: dict[tuple[str, int], float] = {}
    client: dict[int, float] = {}
    first = None
    for topic, t_ns, msg in _complete_records(mcap):
        t = t_ns / 1e9
        first = t if first is None else first
        r = int(msg.get("round", -1))
        times.setdefault((topic, r), t)
        if topic == "/fl/round/train":
            client[r] = max((float(c["duration_s"]) for c in msg["clients"]), default=0.0)
    start = times.get(("/fl/round/eval", 0), first or 0.0)
    rounds = sorted(r for (topic, r) in times if topic == "/fl/round/selection")
    out: dict[int, dict[str, float]] = {}
    previous_end = start
    for r in rounds:
        sel = times[("/fl/round/selection", r)]
        cand = times.get(("/fl/round/candidates", r), sel)
        train = times.get(("/fl/round/train", r), sel)
        # an evaluated round ends with its eval record; another ends with its train record (FedAvg, a fraction
        # of a second, is then counted in the next round's query)
        end = times.get(("/fl/round/eval", r), train)
        out[r] = {"query": cand - previous_end, "select": sel - cand, "train": train - sel,
                  "aggregate+eval": end - train, "client": client.get(r, 0.0)}
        previous_end = end
    return start - (first or start), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    args = parser.parse_args()
    for run in args.runs:
        mcap = run / "rounds.mcap" if run.is_dir() else run
        startup, rounds = phases(mcap)
        print(f"{mcap}: {len(rounds)} rounds; start-up to the round-0 evaluation {startup:.1f} s")
        print("round  " + "  ".join(f"{p:>14}" for p in PHASES) + "  client compute   total")
        for r, p in rounds.items():
            total = sum(p[k] for k in PHASES)
            print(f"{r:5d}  " + "  ".join(f"{p[k]:13.1f}s" for k in PHASES) + f"  {p['client']:13.1f}s  {total:6.1f}s")
        if rounds:
            total = sum(sum(p[k] for k in PHASES) for p in rounds.values())
            share = "  ".join(f"{k} {100 * sum(p[k] for p in rounds.values()) / total:.0f} %" for k in PHASES)
            print(f"mean round {total / len(rounds):.1f} s: {share}")


if __name__ == "__main__":
    main()
