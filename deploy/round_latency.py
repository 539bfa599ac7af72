"""Per-round wall time of a run and where it goes, from the log times of its MCAP round log.

Usage: python deploy/round_latency.py RUN_DIR/rounds.mcap [--json]

Phases of round r (log times t of the round log's messages):
  query  = t(/fl/round/candidates r) - t(end of round r-1)   registration of new nodes + the value query
  train  = t(/fl/round/train r)      - t(/fl/round/selection r)   local training and the reply transfer
  eval   = t(/fl/round/eval r)       - t(/fl/round/train r)       central validation (when run that round)
  total  = t(end of round r)         - t(end of round r-1)       end = last message of the round
Round 0's end is the round-0 evaluation (after the complexity protocol); `setup` is its time from /fl/run.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

from mcap.exceptions import McapError

from fltp_flower.recording.mcap_log import iter_log


def log_times(path: str | Path) -> dict[str, dict[int, float]]:
    """topic -> round -> log time in seconds (the last message of that topic and round); /fl/run under 0.
    A torn file (run still going, or killed) yields its complete chunks."""
    out: dict[str, dict[int, float]] = defaultdict(dict)
    try:
        for topic, log_time, body in iter_log(path):
            out[topic][int(body.get("round", 0))] = log_time / 1e9
    except McapError:
        pass
    return out


def round_latency(path: str | Path) -> dict[str, object]:
    """{"setup_s": float, "rounds": {r: {"query_s", "train_s", "eval_s", "total_s"}}, "mean_total_s": float}."""
    t = log_times(path)
    rounds = sorted(r for r in t.get("/fl/round/selection", {}) if r > 0)

    def end(r: int) -> float:
        return max(times[r] for times in t.values() if r in times)

    start = t["/fl/run"][0]
    per: dict[int, dict[str, float]] = {}
    for r in rounds:
        prev = end(r - 1) if r - 1 == 0 or r - 1 in rounds else start
        row = {"query_s": t["/fl/round/candidates"][r] - prev, "total_s": end(r) - prev}
        if r in t.get("/fl/round/train", {}):
            row["train_s"] = t["/fl/round/train"][r] - t["/fl/round/selection"][r]
            if r in t.get("/fl/round/eval", {}):
                row["eval_s"] = t["/fl/round/eval"][r] - t["/fl/round/train"][r]
        per[r] = row
    totals = [row["total_s"] for row in per.values()]
    return {"setup_s": end(0) - start if 0 in t.get("/fl/round/eval", {}) else float("nan"), "rounds": per,
            "mean_total_s": sum(totals) / len(totals) if totals else float("nan")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mcap")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    result = round_latency(args.mcap)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"setup (complexity protocol + round-0 eval): {result['setup_s']:.1f} s")
    print("round  query_s  train_s  eval_s  total_s")
    for r, row in result["rounds"].items():  # type: ignore[union-attr]
        print(f"{r:5d}  " + "  ".join(f"{row.get(k, float('nan')):7.1f}" for k in ("query_s", "train_s", "eval_s",
                                                                                "total_s")))
    print(f"mean per round: {result['mean_total_s']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
