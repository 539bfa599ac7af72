"""The fault-injection hook itself: parsing of the node-config keys and what each fault does to a reply."""

from __future__ import annotations

import math

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord, Context, Message, MetricRecord, RecordDict
from support.grid_inprocess import set_task_identity

from fltp_flower import protocol as P
from fltp_flower.clientapp.faults import (
    EXTRA_KEY,
    HUGE_FACTOR,
    HUGE_KAPPA,
    HUGE_SPEED,
    WRONG_NUM_EXAMPLES_FACTOR,
    FaultPlan,
    InjectedFault,
    corrupt_arrays,
    corrupt_metrics,
    fault_plan,
    injectable,
)
from fltp_flower.strategies.aggregate import validate_update

REF = {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.ones(3, np.float32),
       "steps": np.array(4, dtype=np.int64)}


def test_no_fault_key_means_no_plan() -> None:
    assert fault_plan({"partition-id": 0}) is None


def test_single_fault_fires_in_every_round_or_the_listed_ones() -> None:
    every = fault_plan({"fault": "raise"})
    assert every is not None and every.at("train", 1) == "raise" and every.at("train", 9) == "raise"
    assert every.at("values", 1) is None  # other phases untouched
    listed = fault_plan({"fault": "slow", "fault-rounds": "2, 3", "fault-seconds": 1.5})
    assert listed == FaultPlan("slow", {2: "slow", 3: "slow"}, "train", 1.5)
    assert [listed.at("train", r) for r in (1, 2, 3, 4)] == [None, "slow", "slow", None]


def test_several_faults_map_to_rounds_in_order() -> None:
    plan = fault_plan({"fault": "nan-weights,bad-shape", "fault-rounds": "1,3", "fault-phase": "values"})
    assert plan is not None
    assert [plan.at("values", r) for r in (1, 2, 3)] == ["nan-weights", None, "bad-shape"]


@pytest.mark.parametrize("config", [
    {"fault": "explode"}, {"fault": "raise", "fault-phase": "nowhere"}, {"fault": "raise,slow"},
    {"fault": "raise,slow", "fault-rounds": "1"}, {"fault": "raise", "fault-rounds": "one"},
])
def test_bad_fault_configs_are_refused(config: dict) -> None:
    with pytest.raises(ValueError):
        fault_plan(config)


@pytest.mark.parametrize("fault", ["nan-weights", "inf-weights", "missing-keys", "extra-keys", "bad-shape",
                                   "bad-dtype"])
def test_every_weight_fault_fails_update_validation(fault: str) -> None:
    assert validate_update(REF, REF) is None
    bad = corrupt_arrays(dict(REF), fault)
    assert validate_update(bad, REF) is not None
    assert np.array_equal(REF["w"], np.arange(6, dtype=np.float32).reshape(2, 3))  # input left intact


def test_weight_fault_details() -> None:
    assert math.isnan(corrupt_arrays(dict(REF), "nan-weights")["w"].flat[0])
    assert set(corrupt_arrays(dict(REF), "missing-keys")) == {"w", "b"}
    assert set(corrupt_arrays(dict(REF), "extra-keys")) == {"w", "b", "steps", EXTRA_KEY}
    assert corrupt_arrays(dict(REF), "bad-shape")["w"].shape == (7,)
    huge = corrupt_arrays(dict(REF), "huge-update")
    assert np.allclose(huge["b"], HUGE_FACTOR) and huge["steps"] == 4  # integer buffers untouched
    # the change is large: a norm bound rejects it, no bound accepts it (values are finite)
    assert validate_update(huge, REF) is None and "norm" in str(validate_update(huge, REF, max_norm=10.0))


def _train_handler(msg: Message, context: Context) -> Message:
    arrays = ArrayRecord({k: Array(v) for k, v in REF.items()})
    metrics = MetricRecord({P.CLIENT_ID: 3, P.NUM_EXAMPLES: 5, P.LOSS: 1.25, P.DURATION: 0.5})
    return Message(RecordDict({"arrays": arrays, "metrics": metrics}), reply_to=msg)


def _call(node_config: dict, server_round: int) -> Message:
    from flwr.app import ConfigRecord

    set_task_identity()
    msg = Message(RecordDict({"config": ConfigRecord({P.SERVER_ROUND: server_round})}), dst_node_id=5,
                  message_type="train")
    msg.metadata.__dict__["_message_id"] = "m1"
    context = Context(run_id=1, node_id=5, node_config=node_config, state=RecordDict(), run_config={})
    return injectable("train")(_train_handler)(msg, context)


def test_injectable_applies_the_planned_fault_only_in_its_round() -> None:
    cfg = {"fault": "raise,nan-loss,extra-keys", "fault-rounds": "1,2,3"}
    with pytest.raises(InjectedFault, match="round 1"):
        _call(cfg, 1)
    assert math.isnan(_call(cfg, 2).content["metrics"][P.LOSS])
    assert _call(cfg, 2).content["metrics"][P.NUM_EXAMPLES] == 5  # counts stay
    assert EXTRA_KEY in _call(cfg, 3).content["arrays"]
    clean = _call(cfg, 4).content
    assert set(clean["arrays"]) == set(REF) and clean["metrics"][P.LOSS] == 1.25


def _metrics(**changes: object) -> MetricRecord:
    return MetricRecord({P.CLIENT_ID: 3, P.NUM_EXAMPLES: 5, P.FEATURE_MIN: [0.0, 1.0, 10.0, 4.0],
                         P.FEATURE_MAX: [2.0, 15.0, 100.0, 60.0], P.KAPPA_MEAN: 4.5, P.LOSS: 1.25, "nll": 3.0,
                         P.DURATION: 0.5, **changes})


def test_report_faults_parse_and_claim_id_needs_a_number() -> None:
    assert fault_plan({"fault": "claim-id=7", "fault-phase": "describe"}).at("describe", 0) == "claim-id=7"
    plan = fault_plan({"fault": "huge-loss,wrong-num-examples", "fault-rounds": "1,2", "fault-phase": "values"})
    assert [plan.at("values", r) for r in (1, 2)] == ["huge-loss", "wrong-num-examples"]
    for bad in ("claim-id", "claim-id=x", "huge-loss=3"):
        with pytest.raises(ValueError):
            fault_plan({"fault": bad})


def test_each_report_fault_changes_what_it_says() -> None:
    def apply(fault: str) -> MetricRecord:
        metrics = _metrics()
        corrupt_metrics(metrics, fault)
        return metrics

    assert apply("huge-feature-max")[P.FEATURE_MAX] == [2.0, HUGE_SPEED, 100.0, 60.0]
    assert all(math.isnan(x) for x in apply("nan-features")[P.FEATURE_MIN])
    inverted = apply("inverted-features")
    assert inverted[P.FEATURE_MIN] == [2.0, 15.0, 100.0, 60.0] and inverted[P.FEATURE_MAX][1] == 1.0
    assert apply("kappa-out-of-range")[P.KAPPA_MEAN] == HUGE_KAPPA
    assert apply("wrong-num-examples")[P.NUM_EXAMPLES] == 5 * WRONG_NUM_EXAMPLES_FACTOR
    assert apply("claim-id=9")[P.CLIENT_ID] == 9
    for fault, value in (("huge-loss", 1e12), ("inf-loss", math.inf)):
        metrics = apply(fault)
        assert metrics[P.LOSS] == metrics["nll"] == metrics[P.KAPPA_MEAN] == value
        assert (metrics[P.CLIENT_ID], metrics[P.NUM_EXAMPLES], metrics[P.DURATION]) == (3, 5, 0.5)
        assert metrics[P.FEATURE_MAX] == [2.0, 15.0, 100.0, 60.0]
