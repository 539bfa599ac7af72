"""Faults survived in a real TLS + authenticated loopback deployment (one deployment, several faulty nodes):
a SuperNode killed in the middle of a train message, a ClientApp that raises / sends NaN weights / wrongly shaped
arrays / answers too late, and a node whose data directory is missing. Each is recorded, never aggregated, the
run goes on, and the killed node rejoins when restarted."""

from __future__ import annotations

import math
import threading
import time

import pytest
import torch
from conftest import WARM_TASK, Loopback

from fltp_flower.recording.mcap_log import read_log

pytestmark = pytest.mark.slow
TIMEOUT = 180.0  # round-timeout: a normal exchange takes 10-60 s idle, up to ~130 s on a loaded 2-core box
KILL_HOLD_S = 60.0  # sn1's round-2 reply waits this long; the kill comes ~1 s after the message arrives
RESTART_AFTER_S = 65.0  # > 2 x 30 s heartbeat: the SuperLink has declared the killed node unavailable
P = "num-partitions=6"
NODES = [
    f"partition-id=0 {P}",  # good
    # killed in round 2, restarted; its round-2 reply is held (slow fault) so the kill lands before it
    # leaves, however fast training is
    f'partition-id=1 {P} fault="slow" fault-rounds="2" fault-seconds={KILL_HOLD_S}',
    f'partition-id=2 {P} fault="raise,nan-weights,bad-shape" fault-rounds="1,2,3"',
    f'partition-id=3 {P} fault="slow" fault-rounds="2" fault-seconds={TIMEOUT + 10}',
    'data-dir="/nonexistent/fltp-vehicle" client-id=40',
]
RUN = {"strategy": "fltp", "f1": 1.0, "data": "synthetic:tiny", "val-size": 18, "batch-size": 16,
       "num-server-rounds": 3, "round-timeout": TIMEOUT}


class Killer:
    """Kills sn1 once it has received its second train message (round 2) and restarts it later."""

    def __init__(self, loopback: Loopback) -> None:
        self.loopback = loopback
        self.killed_at: float | None = None
        self.log_chars_at_kill = 0  # sn1's log up to the kill: the tasks its processes ran before it
        self.restarted = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.stop = threading.Event()

    def _run(self) -> None:
        try:
            log = self.loopback.work / "logs" / "sn1.log"
            while not self.stop.is_set():
                if log.read_text(errors="replace").count("Receiving: train message") >= 2:
                    time.sleep(1.0)  # its ClientApp is now training or holding its reply
                    self.loopback.kill("sn1")
                    self.killed_at = time.monotonic()
                    self.log_chars_at_kill = len(log.read_text(errors="replace"))
                    break
                time.sleep(0.5)
            if self.killed_at is None or self.stop.wait(RESTART_AFTER_S):
                return
            self.loopback.restart("sn1")
            self.restarted.set()
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc


def test_faults_are_recorded_and_the_run_goes_on(loopback: Loopback) -> None:
    loopback.up(NODES)
    killer = Killer(loopback)
    killer.thread.start()
    try:
        out, text = loopback.run_app(RUN, timeout=1500)
    finally:
        killer.stop.set()
        killer.thread.join(timeout=10)
    assert killer.error is None, killer.error
    assert killer.killed_at is not None and killer.restarted.is_set(), text[-3000:]
    log = read_log(out / "rounds.mcap")
    assert "__torn__" not in log
    assert sorted(c["id"] for c in log["/fl/clients"][0]["clients"]) == [0, 1, 2, 3]
    train = {m["round"]: sorted(c["id"] for c in m["clients"]) for m in log["/fl/round/train"]}
    failures: dict[tuple[int, str], dict[int, str]] = {}
    for m in log["/fl/round/failures"]:
        failures.setdefault((m["round"], m["phase"]), {}).update({f["id"]: f["reason"] for f in m["failures"]})
    seen = {"selected": {m["round"]: m["selected"] for m in log["/fl/round/selection"]}, "train": train,
            "failures": failures, "pools": {m["round"]: m["pool"] for m in log["/fl/round/candidates"]}}
    print("observed:", seen)

    # the vehicle without data never registers; its clear error is recorded each time it is asked
    describe = failures[(0, "describe")]
    assert len(describe) == 1 and "/nonexistent/fltp-vehicle" in next(iter(describe.values()))
    # round 1: only the raising client fails
    assert train[1] == [0, 1, 3], seen
    assert set(failures[(1, "train")]) == {2} and "injected fault" in failures[(1, "train")][2]
    # round 2: sn1 killed mid-training, client 3 too late, client 2 sends NaN weights
    assert train[2] == [0], seen
    r2 = failures[(2, "train")]
    assert set(r2) == {1, 2, 3}, seen
    assert "Node Unavailable" in r2[1] or "no reply" in r2[1], r2[1]
    assert "non-finite" in r2[2] and "no reply" in r2[3]
    # round 3: the restarted node is back; client 2's wrongly shaped arrays are rejected
    assert 1 in train[3] and 0 in train[3] and 2 not in train[3], seen
    assert "shape" in failures.get((3, "train"), {}).get(2, ""), seen
    final = torch.load(out / "final_model.pt")
    assert all(torch.isfinite(v).all() for v in final.values() if v.is_floating_point())
    # warm ClientApp processes: the raising node's one process served all its messages (a raising ClientApp
    # is an error reply, not a dead process); after the kill and restart, the killed node's tasks ran in a new
    # process (none of those before the kill: a killed vehicle keeps nothing warm)
    sn2 = [pid for pid, _, _ in loopback.warm_tasks("sn2")]
    assert len(sn2) >= 5 and len(set(sn2)) == 1, sn2
    sn1_log = (loopback.work / "logs" / "sn1.log").read_text(errors="replace")
    before = {int(pid) for pid, _, _ in WARM_TASK.findall(sn1_log[:killer.log_chars_at_kill])}
    after = {int(pid) for pid, _, _ in WARM_TASK.findall(sn1_log[killer.log_chars_at_kill:])}
    assert before and after and not before & after, (before, after)
    evals = {m["round"]: m["metrics"] for m in log["/fl/round/eval"]}
    assert sorted(evals) == [0, 1, 2, 3] and all(math.isfinite(evals[r]["minFDE"]) for r in evals)
