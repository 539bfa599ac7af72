"""`flwr run .` with one poisoning client (run-config `attack`, docs/faults.md): under plain FedAvg the global
model trained with a sign-flipping client is measurably worse than the one trained without it, from the same
seed, data and initial model (both runs are deterministic, so the attack is the only difference).

Measured (docs/faults.md, "Poisoning, measured"): synthetic:tiny, 5 clients all trained (f1 = 1), 2 rounds.
A robust aggregator is one more line in CASES, e.g. `("krum", {"aggregator": "krum"}, False)`: then the attacked
run must stay as good as that aggregator's honest run."""

from __future__ import annotations

import math
import subprocess

import pytest

from fltp_flower.recording.mcap_log import read_log

pytestmark = pytest.mark.slow  # 2 runs of `flwr run` per case, ~2-5 min each on a loaded 2-core box
COMMON = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16, "num-server-rounds": 2, "strategy": "fltp",
          "f1": 1.0, "record-scenes": 1, "init": "builtin:hivt-64-early"}
ATTACK = {"attack": "sign-flip", "attack-clients": "0", "attack-scale": 30.0}
CLIENTS = 5
MARGIN = 0.01  # m of minADE; the attack's effect is several times this (docs/faults.md)
CASES = [  # (aggregator id, its run-config keys, whether one sign-flipping client must degrade the model)
    ("fedavg", {}, True),
]


def _minade(flower, **run_config: object) -> dict[int, float]:
    """minADE of the global model after each round (0 = the initial model) of one run, checked to be clean."""
    out, _ = flower.run(CLIENTS, **COMMON, **run_config)
    log = read_log(out / "rounds.mcap")
    assert not log["/fl/round/failures"], log["/fl/round/failures"]  # the poisoned update is accepted
    for m in log["/fl/round/train"]:  # every client, the attacker included, is aggregated every round
        assert sorted(c["id"] for c in m["clients"]) == list(range(CLIENTS))
    ade = {m["round"]: float(m["metrics"]["minADE"]) for m in log["/fl/round/eval"]}
    assert sorted(ade) == [0, 1, 2] and all(math.isfinite(v) for v in ade.values())
    return ade


@pytest.mark.parametrize(("name", "aggregator", "degrades"), CASES, ids=[c[0] for c in CASES])
def test_one_sign_flipping_client(flower, name: str, aggregator: dict, degrades: bool) -> None:
    honest = _minade(flower, **aggregator)
    attacked = _minade(flower, **aggregator, **ATTACK)
    assert attacked[0] == honest[0]  # the same initial model
    assert honest[2] < honest[0], honest  # honest training improves it
    if degrades:
        assert attacked[2] > honest[2] + MARGIN, (honest, attacked)
        assert attacked[1] > attacked[0], attacked  # the first poisoned round makes the model worse than before
    else:
        assert attacked[2] <= honest[2] + MARGIN, (honest, attacked)


def test_an_attack_without_clients_is_refused_in_one_line_before_anything_is_written(flower) -> None:
    before = set(flower.runs_home.glob("*")) if flower.runs_home.exists() else set()
    proc = subprocess.run(flower.command(2, **{**COMMON, "attack": "sign-flip"}), env=flower.env,
                          capture_output=True, text=True, timeout=600, check=False)
    text = proc.stdout + proc.stderr
    refusals = [line for line in text.splitlines() if "[fltp]" in line]
    assert len(refusals) == 1, text[-3000:]
    assert refusals[0].startswith("[fltp] cannot start: run-config attack='sign-flip' needs attack-clients"), refusals
    assert "[ROUND" not in text
    after = set(flower.runs_home.glob("*")) if flower.runs_home.exists() else set()
    assert after == before  # nothing written
