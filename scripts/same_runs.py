"""Do two round logs record the same run? Compares what a seed determines, topic by topic, bit for bit.

    python scripts/same_runs.py A.mcap B.mcap [A2.mcap B2.mcap ...]
    python scripts/same_runs.py --round0 LOG.mcap ...     # group logs by seed and round-0 minADE, all digits

For each pair it prints, per topic (/fl/clients, /fl/round/candidates, /fl/round/selection, /fl/round/train,
/fl/round/eval): the messages compared and "same" or the first round that differs. Timings, log times and the
run config are not compared (they differ between machines and code versions that set other keys). Exit status 1
when any pair differs.

`--round0`: runs of one seed that start from a random initial model evaluate the same model on the same
validation scenes at round 0 (both depend on the seed and val-size only), so the exact round-0 minADE tells which
runs were made by code of the same numerics; it prints each (seed, value) group and the studies in it.
"""

from __future__ import annotations

import sys
from collections import Counter, defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fltp_flower.recording.mcap_log import read_log

TOPICS = ("/fl/clients", "/fl/round/candidates", "/fl/round/selection", "/fl/round/train", "/fl/round/eval")
VOLATILE = {"duration_s"}  # a client's training time (/fl/round/train): the one key of these topics not set by the seed


def _strip(value: object) -> object:
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [_strip(v) for v in value]
    return value


def compare(a: Path, b: Path) -> bool:
    """Print the per-topic comparison of logs `a` and `b`; True when every topic is the same."""
    la, lb = read_log(a), read_log(b)
    same = True
    print(f"{a}\n{b}")
    for topic in TOPICS:
        ma, mb = [_strip(m) for m in la.get(topic, [])], [_strip(m) for m in lb.get(topic, [])]
        diff = next((i for i, (x, y) in enumerate(zip(ma, mb)) if x != y), None)
        if diff is None and len(ma) == len(mb):
            print(f"  {topic:<22} {len(ma):>3} messages: same")
            continue
        same = False
        where = f"message {diff} (round {ma[diff].get('round', '?')})" if diff is not None else "message count"
        print(f"  {topic:<22} {len(ma):>3} / {len(mb)} messages: differ at {where}")
    return same


def round0_groups(paths: list[Path]) -> None:
    """Print the logs grouped by (seed, exact round-0 minADE), with the study folder of each (logs from `init` or
    without a round-0 evaluation are left out and counted)."""
    groups: dict[tuple[int, str], list[str]] = defaultdict(list)
    skipped = 0
    for path in paths:
        log = read_log(path)
        run, evals = log["/fl/run"][0], log.get("/fl/round/eval", [])
        if run.get("config", {}).get("init") or not evals or evals[0]["round"] != 0:
            skipped += 1
            continue
        sizes = [i for i, part in enumerate(path.parts) if part in ("small", "paper", "smoke")]
        study = path.parts[sizes[-1] - 1] if sizes and sizes[-1] > 0 else str(path.parent)
        groups[(int(run["seed"]), repr(evals[0]["metrics"]["minADE"]))].append(study)
    print(f"{'seed':>4}  {'round-0 minADE':<20} {'runs':>4}  studies")
    for (seed, value), studies in sorted(groups.items()):
        print(f"{seed:>4}  {value:<20} {len(studies):>4}  " + ", ".join(f"{k} {n}" for k, n in sorted(Counter(studies).items())))
    print(f"({skipped} logs left out: started from init, or no round-0 evaluation)")


def main() -> None:
    if sys.argv[1:2] == ["--round0"]:
        round0_groups([Path(p) for p in sys.argv[2:]])
        return
    paths = [Path(p) for p in sys.argv[1:]]
    if not paths or len(paths) % 2:
        sys.exit(__doc__)
    results = [compare(a, b) for a, b in zip(paths[::2], paths[1::2])]
    print(f"{sum(results)} of {len(results)} pairs record the same run")
    sys.exit(0 if all(results) else 1)


if __name__ == "__main__":
    main()
