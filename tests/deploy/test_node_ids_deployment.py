"""Identity from the operator (run-config `node-ids`) over a real TLS + SuperNode-authenticated loopback
deployment: a vehicle that claims another vehicle's client id is refused, the honest vehicle still trains."""

from __future__ import annotations

import math

import pytest
from conftest import Loopback

from fltp_flower.recording.mcap_log import read_log

pytestmark = pytest.mark.slow
P = "num-partitions=3"
NODES = [f"partition-id=0 {P}", f"partition-id=1 {P}",
         f'partition-id=2 {P} fault="claim-id=1" fault-phase="describe"']  # sn2 says it is client 1
RUN = {"strategy": "fltp", "f1": 1.0, "data": "synthetic:tiny", "val-size": 18, "batch-size": 16,
       "num-server-rounds": 1, "round-timeout": 300.0}


def test_a_vehicle_claiming_another_vehicles_id_is_refused_and_the_honest_one_trains(loopback: Loopback) -> None:
    loopback.up(NODES)  # keys/sn<i>(.pub), each registered with the SuperLink
    node_ids = loopback.work / "keys" / "node-ids.csv"
    node_ids.write_text("# client_id,key\n0,sn0.pub\n1,sn1.pub\n2,sn2.pub\n")  # what the operator registered
    online = {int(n) for n in loopback.online_nodes()}
    assert len(online) == 3

    out, text = loopback.run_app({**RUN, "node-ids": str(node_ids)}, timeout=1200)
    assert f"client ids from SuperNode keys: 3 in {node_ids}" in text
    log = read_log(out / "rounds.mcap")
    assert [c["id"] for c in log["/fl/clients"][0]["clients"]] == [0, 1]  # client 1 from sn1, not refused
    refused = [(m["round"], f) for m in log["/fl/round/failures"] if m["phase"] == "describe" for f in m["failures"]]
    assert refused and {f["id"] for _, f in refused} < online and len({f["id"] for _, f in refused}) == 1
    for _, f in refused:  # only sn2, in every round it is described, by its key
        assert f["claimed_id"] == 1
        assert "claims client id 1, but its SuperNode key" in f["reason"], f
        assert "is client 2's in the node-ids file" in f["reason"], f
    assert not [m for m in log["/fl/round/failures"] if m["phase"] != "describe"]
    (train,) = log["/fl/round/train"]
    assert sorted(c["id"] for c in train["clients"]) == [0, 1]  # the honest vehicle 1 trained
    assert all(math.isfinite(c["loss"]) for c in train["clients"])
