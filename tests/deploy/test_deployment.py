"""The app deployed over a real SuperLink on 127.0.0.1: TLS, SuperNode authentication with registered keys,
an unregistered node refused, two rounds of FLTP-DR over the two authenticated nodes (deploy/up.sh, down.sh)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time

import pytest
import torch
from conftest import DEPLOY, Loopback

from fltp_flower.models.hivt import HiVT
from fltp_flower.recording.mcap_log import read_log, read_metadata

pytestmark = pytest.mark.slow
RUN = {"strategy": "fltp-dr", "data": "synthetic:tiny", "val-size": 18, "batch-size": 16, "num-server-rounds": 2,
       "f1": 1.0, "nu": 1, "round-timeout": 600.0}


def _by_round(log: dict, topic: str) -> dict[int, dict]:
    return {m["round"]: m for m in log[topic]}


def _wait_exit(proc: subprocess.Popen, seconds: float) -> int | None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.5)
    return proc.poll()


def test_tls_authenticated_deployment_runs_fltp_dr(loopback: Loopback) -> None:
    loopback.up(["partition-id=0 num-partitions=2", "partition-id=1 num-partitions=2"])
    host, port = loopback.address.split(":")
    assert host == "127.0.0.1" and int(port) != 39091
    assert len(loopback.online_nodes()) == 2

    # a third SuperNode whose key was never registered is refused and exits
    subprocess.run([str(DEPLOY / "gen-keys.sh"), str(loopback.work / "keys"), "rogue"], check=True,
                   capture_output=True)
    rogue = loopback.start_supernode("rogue", "partition-id=1 num-partitions=2", loopback.work / "keys" / "rogue")
    assert _wait_exit(rogue, 120) not in (None, 0), loopback.logs_tail()
    assert "Failed to activate SuperNode" in (loopback.work / "logs" / "rogue.log").read_text()
    assert len(loopback.online_nodes()) == 2

    # TLS is required: a plain-HTTP client and one that does not trust our CA both fail
    for name, extra in (("plain", "insecure = true"), ("untrusted", "")):
        home = loopback.work / f"home-{name}"
        home.mkdir()
        (home / "config.toml").write_text(f'[superlink]\ndefault = "x"\n\n[superlink.x]\naddress = '
                                          f'"{loopback.address}"\n{extra}\n')
        probe = loopback.cli("supernode", "list", "x", "--format", "json", home=home)
        assert probe.returncode != 0 or '"success": false' in probe.stdout, (name, probe.stdout)

    out, _ = loopback.run_app(RUN, timeout=1200)
    log = read_log(out / "rounds.mcap")
    assert "__torn__" not in log and read_metadata(out / "rounds.mcap")["strategy"] == "fltp-dr"
    clients = {c["id"]: c for c in log["/fl/clients"][0]["clients"]}
    assert sorted(clients) == [0, 1]
    selection, train = _by_round(log, "/fl/round/selection"), _by_round(log, "/fl/round/train")
    assert sorted(selection) == sorted(train) == [1, 2]
    top_kappa = max(clients, key=lambda c: (clients[c]["kappa_mean"], -c))
    for r in (1, 2):
        assert sorted(selection[r]["selected"]) == [0, 1]
        assert {x["id"]: x["rule"] for x in selection[r]["rules"]}[top_kappa] == "top-complexity"
        assert sorted(x["id"] for x in train[r]["clients"]) == [0, 1]
        assert all(x["num_examples"] == clients[x["id"]]["num_examples"] for x in train[r]["clients"])
        assert all(math.isfinite(x["loss"]) for x in train[r]["clients"])
    assert not log["/fl/round/failures"]
    assert sorted(_by_round(log, "/fl/round/eval")) == [0, 1, 2]
    final = torch.load(out / "final_model.pt")
    model = HiVT.from_preset("hivt-64")
    model.load_state_dict(final)
    assert all(torch.isfinite(v).all() for v in final.values() if v.is_floating_point())
    initial = HiVT.from_preset("hivt-64").state_dict()
    assert not all(torch.equal(final[k], v) for k, v in initial.items())

    latency = subprocess.run([sys.executable, str(DEPLOY / "round_latency.py"), str(out / "rounds.mcap"), "--json"],
                             capture_output=True, text=True, check=True)
    figures = json.loads(latency.stdout)
    assert sorted(figures["rounds"]) == ["1", "2"] and figures["mean_total_s"] > 0
    print(f"deployment per-round latency: {figures}")

    # warm ClientApp: every message of the run (describe, complexity, 2 x (values, train)) ran in one process
    first = {name: loopback.warm_tasks(name) for name in ("sn0", "sn1")}
    for name, tasks in first.items():
        assert len(tasks) >= 6 and len({pid for pid, _, _ in tasks}) == 1, (name, tasks)
        assert [n for _, n, _ in tasks] == list(range(1, len(tasks) + 1)), (name, tasks)
    # a second run on the same nodes gets a fresh interpreter (same PID, task count restarts): nothing carries over
    out2, _ = loopback.run_app({**RUN, "num-server-rounds": 1}, timeout=1200)
    assert sorted(_by_round(read_log(out2 / "rounds.mcap"), "/fl/round/eval")) == [0, 1]
    for name, before in first.items():
        after = loopback.warm_tasks(name)[len(before):]
        assert after and after[0][0] == before[0][0] and after[0][1] == 1 and after[0][2] != before[0][2], after
        assert "restarting the interpreter" in (loopback.work / "logs" / f"{name}.log").read_text()
