"""The poisoning faults on real HiVT-64 weights: sign-flip sends g − s·(t − g), scale-to-target g + s·(0 − g),
through the packed wire format of a train reply, with the reported scalars left honest, and within the server's
norm bound exactly when s is chosen as docs/faults.md says."""

from __future__ import annotations

import math

import numpy as np
import pytest
from flwr.app import ConfigRecord, Context, Message, MetricRecord, RecordDict
from support.grid_inprocess import set_task_identity

from fltp_flower import protocol as P
from fltp_flower import wire
from fltp_flower.clientapp.faults import AttackPlan, attack_plan, fault_plan, injectable, poison_arrays
from fltp_flower.config import RunConfig
from fltp_flower.models.registry import model_family
from fltp_flower.strategies.aggregate import flatten, float_arrays, validate_update

STEP = "injected.steps"  # an integer buffer (HiVT-64 has none): poisoning must leave it as trained


@pytest.fixture(scope="module")
def weights() -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(g, t): the real HiVT-64 initial weights and a seeded stand-in for one local training step from them."""
    g = {k: v.numpy().copy() for k, v in model_family("hivt-64").build(dropout=0.1).state_dict().items()}
    rng = np.random.default_rng(0)
    t = {k: (v + 1e-3 * rng.standard_normal(v.shape)).astype(v.dtype) for k, v in g.items()}
    g[STEP], t[STEP] = np.array(4, dtype=np.int64), np.array(5, dtype=np.int64)
    return g, t


def _flat(arrays: dict[str, np.ndarray], reference: dict[str, np.ndarray]) -> np.ndarray:
    return flatten(arrays, float_arrays(reference)).astype(np.float64)


@pytest.mark.parametrize("scale", [1.0, 2.5, 0.3])
def test_sign_flip_negates_and_scales_the_update(weights, scale: float) -> None:
    g, t = weights
    p = poison_arrays(t, g, "sign-flip", scale)
    assert list(p) == list(t) and all(p[k].dtype == t[k].dtype and p[k].shape == t[k].shape for k in t)
    honest, sent = _flat(t, g) - _flat(g, g), _flat(p, g) - _flat(g, g)
    np.testing.assert_allclose(sent, -scale * honest, rtol=0, atol=1e-6)
    cos = float(sent @ honest / (np.linalg.norm(sent) * np.linalg.norm(honest)))
    assert cos == pytest.approx(-1.0, abs=1e-6)
    assert np.linalg.norm(sent) == pytest.approx(scale * np.linalg.norm(honest), rel=1e-4)
    assert p[STEP] == 5  # non-float arrays: the trained ones


@pytest.mark.parametrize("scale", [1.0, 0.5, 3.0])
def test_scale_to_target_moves_s_of_the_way_to_zero(weights, scale: float) -> None:
    g, t = weights
    p = poison_arrays(t, g, "scale-to-target", scale)
    for key in float_arrays(g):
        np.testing.assert_allclose(p[key], (1.0 - scale) * g[key].astype(np.float64), rtol=1e-6, atol=1e-7)
    assert np.linalg.norm(_flat(p, g) - _flat(g, g)) == pytest.approx(scale * np.linalg.norm(_flat(g, g)), rel=1e-5)
    assert not np.any(poison_arrays(t, g, "scale-to-target", 1.0)[float_arrays(g)[0]])  # s = 1: the zero model
    assert p[STEP] == 5


@pytest.mark.parametrize("fault", ["sign-flip", "scale-to-target"])
def test_the_documented_scale_keeps_the_update_within_the_norm_bound(weights, fault: str) -> None:
    """s_max = B / ‖t − g‖ (sign-flip) or B / ‖g‖ (scale-to-target): just below it passes, just above is refused."""
    g, t = weights
    base = _flat(t, g) - _flat(g, g) if fault == "sign-flip" else _flat(g, g)
    bound = 0.5 * float(np.linalg.norm(base))
    s_max = bound / float(np.linalg.norm(base))
    assert validate_update(poison_arrays(t, g, fault, 0.999 * s_max), g, bound) is None
    assert "exceeds the bound" in str(validate_update(poison_arrays(t, g, fault, 1.001 * s_max), g, bound))


def test_poisoning_refuses_mismatched_weights_and_unknown_kinds(weights) -> None:
    g, t = weights
    with pytest.raises(ValueError, match="different tensors"):
        poison_arrays({k: v for k, v in t.items() if k != STEP}, g, "sign-flip", 1.0)
    with pytest.raises(ValueError, match="not a poisoning fault"):
        poison_arrays(t, g, "nan-weights", 1.0)


# ------------------------------------------------------------ through the ClientApp hook (packed replies)
def _call(weights, node_config: dict, run_config: dict, server_round: int = 1, client_id: int = 3) -> Message:
    g, t = weights
    set_task_identity()

    def handler(msg: Message, context: Context) -> Message:
        metrics = MetricRecord({P.CLIENT_ID: client_id, P.NUM_EXAMPLES: 7, P.LOSS: 1.25, P.DURATION: 0.5})
        return Message(RecordDict({"arrays": wire.pack_like(t, msg.content["arrays"]), "metrics": metrics}),
                       reply_to=msg)

    msg = Message(RecordDict({"arrays": wire.pack(g), "config": ConfigRecord({P.SERVER_ROUND: server_round})}),
                  dst_node_id=5, message_type="train")
    msg.metadata.__dict__["_message_id"] = "m1"
    context = Context(run_id=1, node_id=5, node_config=node_config, state=RecordDict(), run_config=run_config)
    return injectable("train")(handler)(msg, context)


def _check_poisoned(weights, reply: Message, fault: str, scale: float) -> None:
    g, t = weights
    record = reply.content["arrays"]
    assert wire.is_packed(record)
    assert record[wire.LAYOUT_KEY].numpy().tobytes() == wire.pack(t)[wire.LAYOUT_KEY].numpy().tobytes()
    got, want = wire.unpack(record), poison_arrays(t, g, fault, scale)
    assert all(np.array_equal(got[k], want[k]) for k in want)
    metrics = reply.content["metrics"]  # the reported scalars stay the honest ones
    assert (metrics[P.LOSS], metrics[P.NUM_EXAMPLES], metrics[P.CLIENT_ID]) == (1.25, 7, 3)


def _unchanged(weights, reply: Message) -> bool:
    got = wire.unpack(reply.content["arrays"])
    return all(np.array_equal(got[k], v) for k, v in weights[1].items())


def test_node_config_sign_flip_poisons_the_packed_reply_in_its_rounds(weights) -> None:
    cfg = {"fault": "sign-flip", "fault-scale": 2.0, "fault-rounds": "2"}
    assert _unchanged(weights, _call(weights, cfg, {}, server_round=1))
    _check_poisoned(weights, _call(weights, cfg, {}, server_round=2), "sign-flip", 2.0)
    _check_poisoned(weights, _call(weights, {"fault": "scale-to-target"}, {}), "scale-to-target", 1.0)


def test_run_config_attack_poisons_only_the_named_clients(weights) -> None:
    run_config = {"attack": "sign-flip", "attack-clients": "0, 3", "attack-scale": 1.5}
    _check_poisoned(weights, _call(weights, {"partition-id": 3}, run_config), "sign-flip", 1.5)
    assert _unchanged(weights, _call(weights, {"partition-id": 4}, {**run_config, "attack-clients": "4"},
                                     client_id=3))
    assert _unchanged(weights, _call(weights, {"partition-id": 3}, {"attack": ""}))


def test_attack_keys_parse_and_bad_values_name_their_key() -> None:
    assert attack_plan({}) is None and attack_plan({"attack": "", "attack-clients": "1"}) is None
    cfg = RunConfig.from_flower({"attack": "scale-to-target", "attack-clients": "2,5", "attack-scale": 0.25})
    assert attack_plan({"attack": cfg.attack, "attack-clients": cfg.attack_clients,
                        "attack-scale": cfg.attack_scale}) == AttackPlan("scale-to-target", frozenset({2, 5}), 0.25)
    assert RunConfig().attack == "" and RunConfig().attack_scale == 1.0
    for bad, key in (({"attack": "flip"}, "attack="), ({"attack": "sign-flip"}, "needs attack-clients"),
                     ({"attack": "sign-flip", "attack-clients": "a"}, "attack-clients"),
                     ({"attack": "sign-flip", "attack-clients": "1", "attack-scale": math.inf}, "attack-scale")):
        with pytest.raises(ValueError, match=key):
            attack_plan(bad)


def test_poisoning_faults_parse_with_their_scale_and_only_for_train() -> None:
    plan = fault_plan({"fault": "sign-flip", "fault-scale": "3"})
    assert plan is not None and plan.at("train", 4) == "sign-flip" and plan.scale == 3.0
    assert fault_plan({"fault": "scale-to-target"}).scale == 1.0  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="train replies only"):
        fault_plan({"fault": "sign-flip", "fault-phase": "values"})
    with pytest.raises(ValueError, match="fault-scale"):
        fault_plan({"fault": "sign-flip", "fault-scale": "big"})
