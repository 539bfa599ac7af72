"""What clients report is checked (issue 13): FLTPStrategy against the real ClientApp over an in-process Grid,
with nodes that lie (fault injection). Each lie is refused, the client is left out of that step, the reason is
on /fl/round/failures, and the honest clients' norm constants, κ̄ and values are what they would be without it."""

from __future__ import annotations

import numpy as np
import pytest
from flwr.app import ArrayRecord
from support.grid_inprocess import InProcessGrid

from fltp_flower import protocol as P
from fltp_flower.clientapp.app import app
from fltp_flower.clientapp.faults import HUGE_SPEED
from fltp_flower.config import RunConfig
from fltp_flower.corpus import cached_corpus, ensure_manifest
from fltp_flower.models.registry import model_family
from fltp_flower.recording.mcap_log import RoundLog, read_log
from fltp_flower.serverapp.run import build_selector
from fltp_flower.strategies.fltp import FLTPStrategy
from fltp_flower.strategies.reports import MAX_SPEED_MPS, key_fingerprint, partition_sizes

pytestmark = pytest.mark.slow  # synthetic:tiny data once, then describe/complexity and a few 1-epoch trainings
BASE = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16}


@pytest.fixture(autouse=True)
def _isolated_data_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path_factory.getbasetemp() / "fltp-data"))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def _nodes(num: int, faults: dict[int, dict]) -> dict[int, dict]:
    """Node n = partition n of `num`, with node n's fault keys."""
    return {n: {"partition-id": n, "num-partitions": num, **faults.get(n, {})} for n in range(num)}


def _strategy(run_config: dict, num: int, log: RoundLog | None = None, **kwargs) -> FLTPStrategy:
    cfg = RunConfig.from_flower(run_config)
    return FLTPStrategy(build_selector(cfg, num), seed=cfg.seed, train_config={}, round_log=log,
                        query_timeout=60, wait_for_nodes_s=0, **kwargs)


def _failures(rec: dict, phase: str, server_round: int | None = None) -> dict[int, str]:
    return {f["id"]: f["reason"] for m in rec["/fl/round/failures"] if m["phase"] == phase
            and (server_round is None or m["round"] == server_round) for f in m["failures"]}


def _start() -> ArrayRecord:
    cfg = RunConfig.from_flower({**BASE, "strategy": "fltp"})
    return ArrayRecord(model_family(cfg.model).build(dropout=cfg.dropout).state_dict())


# ------------------------------------------------------------------ describe and complexity (round 0)
REGISTRATION = 9
REGISTRATION_FAULTS = {  # node (= partition) -> (fault keys, phase it is refused in, words of the reason)
    3: ({"fault": "huge-feature-max", "fault-phase": "describe"}, "describe", "feature-max of v 1e+13 outside"),
    4: ({"fault": "nan-features", "fault-phase": "describe"}, "describe", "non-finite feature-min of t nan"),
    5: ({"fault": "inverted-features", "fault-phase": "describe"}, "describe", "> max"),
    6: ({"fault": "wrong-num-examples", "fault-phase": "describe"}, "describe", "scenes of its manifest partition"),
    7: ({"fault": "kappa-out-of-range", "fault-phase": "complexity"}, "complexity", "kappa-mean 1e+09 outside"),
    8: ({"fault": "claim-id=99", "fault-phase": "describe"}, "describe", "client id 99 is not a partition"),
}


def test_bad_describe_and_complexity_reports_are_refused_and_move_nothing(tmp_path) -> None:
    run_config = {**BASE, "strategy": "fltp-dr", "f1": 0.5}
    sizes = partition_sizes(ensure_manifest(cached_corpus(BASE["data"]), REGISTRATION, 0.5, 0, 18).clients)
    grid = InProcessGrid(app, _nodes(REGISTRATION, {n: f for n, (f, _, _) in REGISTRATION_FAULTS.items()}),
                         run_config)
    with RoundLog(tmp_path / "rounds.mcap") as log:
        strategy = _strategy(run_config, REGISTRATION, log, partition_sizes=sizes)
        assert strategy.register(grid, 0) == [0, 1, 2]
    rec = read_log(tmp_path / "rounds.mcap")

    # the lies really left the ClientApp (1e13 m/s in node 3's describe reply) ...
    lie = next(r for r in grid.replies if r.metadata.src_node_id == 3 and r.metadata.message_type == P.DESCRIBE)
    assert lie.content["metrics"][P.FEATURE_MAX][1] == HUGE_SPEED
    # ... and each was refused in its phase with its reason (describe failures by node id)
    for node, (_, phase, words) in REGISTRATION_FAULTS.items():
        assert words in _failures(rec, phase, 0)[node], (node, _failures(rec, phase, 0))
    assert set(_failures(rec, "describe", 0)) == {n for n, (_, p, _) in REGISTRATION_FAULTS.items() if p == "describe"}
    assert set(_failures(rec, "complexity", 0)) == {7}
    assert [c["id"] for c in rec["/fl/clients"][0]["clients"]] == [0, 1, 2]

    # the norm constants and κ̄ are those of the same federation without the liars (node 7's describe was honest)
    honest = InProcessGrid(app, _nodes(REGISTRATION, {}), run_config)
    honest.offline = {3, 4, 5, 6, 8}
    reference = _strategy(run_config, REGISTRATION, partition_sizes=sizes)
    assert reference.register(honest, 0) == [0, 1, 2, 7]
    assert strategy.norm == reference.norm and strategy.norm.fmax[1] <= MAX_SPEED_MPS
    for cid in (0, 1, 2):
        assert strategy.clients[cid].kappa_mean == reference.clients[cid].kappa_mean
        assert 0.0 <= strategy.clients[cid].kappa_mean <= strategy.norm.s


# ------------------------------------------------------------------ identity
def test_a_node_claiming_an_online_clients_id_is_refused_and_a_moved_client_takes_it_back(tmp_path) -> None:
    run_config = {**BASE, "strategy": "fltp", "f1": 1.0}
    nodes = {**_nodes(4, {3: {"fault": "claim-id=1", "fault-phase": "describe"}}),
             10: {"partition-id": 0, "num-partitions": 4},  # a second node with client 0's id (and data)
             20: {"partition-id": 2, "num-partitions": 4}}  # client 2's id claimed twice at once (nodes 2, 20)
    grid = InProcessGrid(app, nodes, run_config)
    grid.offline = {10}
    with RoundLog(tmp_path / "rounds.mcap") as log:
        strategy = _strategy(run_config, 4, log)
        assert strategy.register(grid, 0) == [0]  # 1 by node 1; node 3 claims 1 too
        grid.offline = set()
        assert strategy.register(grid, 1) == [0]
        grid.offline = {0, 20}  # client 0's node goes offline; node 10 may take the id
        assert strategy.register(grid, 2) == [0, 2]
    rec = read_log(tmp_path / "rounds.mcap")
    r0, r1, r2 = (_failures(rec, "describe", r) for r in (0, 1, 2))
    assert set(r0) == {1, 3, 2, 20}  # nodes 1 and 3 both claim id 1, nodes 2 and 20 id 2, at once
    assert "claims client id 1, as do nodes [3] at the same time" in r0[1]
    assert "claims client id 2, as do nodes [20] at the same time" in r0[2]
    assert r1[10] == "claims client id 0, held by online node 0"
    assert "at the same time" in r1[1] and "at the same time" in r1[3]
    assert 10 not in r2 and strategy.clients[0].node_id == 10  # moved: the old node is offline
    assert strategy.clients[2].node_id == 2 and set(r2) == {1, 3}
    assert sorted(c["id"] for m in rec["/fl/clients"] for c in m["clients"]) == [0, 2]  # not re-registered


def test_with_bound_node_keys_only_the_registered_key_takes_an_id_back(tmp_path) -> None:
    run_config = {**BASE, "strategy": "fltp", "f1": 1.0}
    nodes = {**_nodes(2, {}), 10: {"partition-id": 0, "num-partitions": 2},
             12: {"partition-id": 0, "num-partitions": 2}}
    grid = InProcessGrid(app, nodes, run_config, public_keys={0: b"key-0", 1: b"key-1", 10: b"key-10", 12: b"key-0"})
    grid.offline = {10, 12}
    with RoundLog(tmp_path / "rounds.mcap") as log:
        strategy = _strategy(run_config, 2, log, bind_node_keys=True)
        assert strategy.register(grid, 0) == [0, 1]
        grid.offline = {0, 12}
        assert strategy.register(grid, 1) == [1]  # node 10 has another key: refused although 0 is offline
        grid.offline = {0, 10}
        assert strategy.register(grid, 2) == [0, 1]  # node 12 holds client 0's key
    r1 = _failures(read_log(tmp_path / "rounds.mcap"), "describe", 1)
    assert "claims client id 0, bound to another SuperNode key" in r1[10]
    assert strategy.clients[0].node_id == 12


def test_with_node_ids_only_the_node_whose_key_disagrees_is_refused(tmp_path) -> None:
    run_config = {**BASE, "strategy": "fltp", "f1": 1.0}
    nodes = {**_nodes(3, {2: {"fault": "claim-id=1", "fault-phase": "describe"}}),  # node 2 claims client 1's id
             4: {"partition-id": 0, "num-partitions": 3},  # client 0's id from an unlisted key, 0 online
             10: {"partition-id": 0, "num-partitions": 3}}  # client 0 moved: its key on a new node
    keys = {0: b"key-0", 1: b"key-1", 2: b"key-2", 4: b"key-4", 10: b"key-0"}
    grid = InProcessGrid(app, nodes, run_config, public_keys=keys)
    grid.offline = {10}
    node_ids = {key_fingerprint(b"key-0"): 0, key_fingerprint(b"key-1"): 1, key_fingerprint(b"key-2"): 2}
    with RoundLog(tmp_path / "rounds.mcap") as log:
        strategy = _strategy(run_config, 3, log, node_ids=node_ids)
        assert strategy.register(grid, 0) == [0, 1]  # the honest client 1 is not refused with the liar
        grid.offline = {0, 4}
        assert strategy.register(grid, 1) == [0, 1]
        # the same federation without node-ids: one lying node takes the honest one out with it
        grid.offline = {10}
        assert _strategy(run_config, 3).register(grid, 0) == []
    rec = read_log(tmp_path / "rounds.mcap")
    r0 = {f["id"]: f for m in rec["/fl/round/failures"] if m["round"] == 0 for f in m["failures"]}
    assert set(r0) == {2, 4}
    assert "claims client id 1, but its SuperNode key" in r0[2]["reason"]
    assert "is client 2's in the node-ids file" in r0[2]["reason"] and r0[2]["claimed_id"] == 1
    assert "is not in the node-ids file" in r0[4]["reason"] and r0[4]["claimed_id"] == 0
    assert set(_failures(rec, "describe", 1)) == {2}  # the liar again; node 10 holds client 0's key: moved
    assert strategy.clients[0].node_id == 10 and strategy.clients[1].node_id == 1


# ------------------------------------------------------------------ values query and training
ROUND_FAULTS = {  # node (= partition) -> (fault keys, phase, words of the reason)
    2: ({"fault": "huge-loss", "fault-phase": "values"}, "query", "loss 1e+12 outside the bound"),
    3: ({"fault": "inf-loss", "fault-phase": "values"}, "query", "non-finite loss inf"),
    4: ({"fault": "wrong-num-examples", "fault-phase": "values"}, "query", "differs from the"),
    5: ({"fault": "huge-loss"}, "train", "training loss 1e+12 outside the bound"),
    6: ({"fault": "wrong-num-examples"}, "train", "differs from the"),
}


def test_bad_losses_and_counts_are_left_out_of_selection_and_fedavg(tmp_path) -> None:
    num = 7
    run_config = {**BASE, "strategy": "high-loss", "f1": 1.0}  # queries every loss, trains everyone
    grid = InProcessGrid(app, _nodes(num, {n: f for n, (f, _, _) in ROUND_FAULTS.items()}), run_config)
    with RoundLog(tmp_path / "rounds.mcap") as log:
        _strategy(run_config, num, log).start(grid, _start(), num_rounds=1)
    rec = read_log(tmp_path / "rounds.mcap")
    for node, (_, phase, words) in ROUND_FAULTS.items():
        assert words in _failures(rec, phase, 1)[node], (node, _failures(rec, phase, 1))
    assert set(_failures(rec, "query", 1)) == {2, 3, 4} and set(_failures(rec, "train", 1)) == {5, 6}
    losses = {row["id"]: row.get("loss") for row in rec["/fl/round/candidates"][0]["values"]}
    assert {c for c, v in losses.items() if v is None} == {2, 3, 4}  # their values were not used ...
    assert all(v is not None and np.isfinite(v) and v < 1e6 for c, v in losses.items() if c not in (2, 3, 4))
    rules = {r["id"]: r["rule"] for r in rec["/fl/round/selection"][0]["rules"]}
    assert {c for c, r in rules.items() if r == "top-loss"} == {0, 1, 5, 6}  # ... only to fill up the k1
    k = {c["id"]: c["num_examples"] for c in rec["/fl/clients"][0]["clients"]}
    train = rec["/fl/round/train"][0]["clients"]
    assert sorted(c["id"] for c in train) == [0, 1, 2, 3, 4]
    assert all(c["num_examples"] == k[c["id"]] for c in train)  # FedAvg weights are the registered K_c


@pytest.mark.parametrize("name", ["fltp-nll", "fltp-au"])
def test_bad_nll_and_au_are_left_out_of_the_candidates(name: str, tmp_path) -> None:
    num = 5
    run_config = {**BASE, "strategy": name, "f1": 0.2, "f2": 1.0}  # k1 = 1 of the 5 candidates
    faults = {3: {"fault": "huge-loss", "fault-phase": "values"}, 4: {"fault": "inf-loss", "fault-phase": "values"}}
    grid = InProcessGrid(app, _nodes(num, faults), run_config)
    with RoundLog(tmp_path / "rounds.mcap") as log:
        strategy = _strategy(run_config, num, log)
        strategy.start_round = 2  # round 1 queries nothing; round 2 is the first with a candidate pool
        strategy.start(grid, _start(), num_rounds=2)
    rec = read_log(tmp_path / "rounds.mcap")
    key = "nll" if name == "fltp-nll" else "au"
    failures = _failures(rec, "query", 2)
    assert set(failures) == {3, 4}
    assert f"{key} 1e+12 outside the bound" in failures[3] and f"non-finite {key} inf" in failures[4]
    values = {row["id"]: row.get(key) for row in rec["/fl/round/candidates"][0]["values"]}
    assert {c for c, v in values.items() if v is not None} == {0, 1, 2}
    (selection,) = rec["/fl/round/selection"]
    assert selection["selected"][0] in (0, 1, 2)
    assert selection["rules"][0]["rule"] == ("top-nll" if name == "fltp-nll" else "median-au")
