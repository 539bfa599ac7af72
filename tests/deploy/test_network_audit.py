"""What crosses the network from a vehicle: every ClientApp reply, driven with real Messages, holds only the
model's weight arrays and a bounded set of scalar metrics -- no scene data, no per-scene values (SPEC §3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, RecordDict
from support.grid_inprocess import set_task_identity, wire_bytes

from fltp_flower import protocol as P
from fltp_flower.clientapp.app import app
from fltp_flower.config import RunConfig
from fltp_flower.models.registry import model_family

pytestmark = pytest.mark.slow  # one local training + data generation: ~10 s idle, ~35 s on a loaded box
RUN_CONFIG = {"data": "synthetic:tiny", "val-size": 18, "batch-size": 16}
SMALL = 8 * 1024  # bytes allowed beyond the arrays: record framing, metric names and values
PER_ARRAY = 512  # per tensor: .npy header (128 B), its key, content ids of the array and its chunk (~300 B seen)
FEATURE_LISTS = {P.FEATURE_MIN, P.FEATURE_MAX}


@pytest.fixture(autouse=True)
def _isolated_data_home(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path_factory.getbasetemp() / "fltp-data"))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def _ask(context: Context, message_type: str, content: RecordDict) -> Message:
    set_task_identity(7, context.node_id)
    msg = Message(content, dst_node_id=context.node_id, message_type=message_type)
    msg.metadata.__dict__["_message_id"] = f"m-{message_type}"
    reply = app(msg, context)
    assert not reply.has_error(), reply.error.reason if reply.has_error() else ""
    assert reply.metadata.reply_to_message_id == msg.metadata.message_id
    return reply


def _audit_metrics(reply: Message) -> None:
    records = reply.content
    assert set(records.keys()) <= {"metrics", "arrays", "config"}
    for metrics in records.metric_records.values():
        assert len(metrics) <= 12  # a fixed handful of statistics, not one value per scene
        for key, value in metrics.items():
            if isinstance(value, list):
                assert key in FEATURE_LISTS and len(value) == 4, (key, value)  # 4 features, not per scene
                assert all(isinstance(v, float) and math.isfinite(v) for v in value)
            else:
                assert isinstance(value, (int, float)) and not isinstance(value, bool), (key, value)


def test_every_reply_holds_only_weights_and_scalars() -> None:
    cfg = RunConfig.from_flower(RUN_CONFIG)
    family = model_family(cfg.model)
    model = family.build(dropout=cfg.dropout)
    arrays = ArrayRecord(model.state_dict())
    model_bytes = arrays.count_bytes()
    context = Context(run_id=7, node_id=11, node_config={"partition-id": 1, "num-partitions": 2}, state=RecordDict(),
                      run_config=dict(RUN_CONFIG))

    describe = _ask(context, P.DESCRIBE, RecordDict({"config": ConfigRecord({P.SERVER_ROUND: 0})}))
    num_scenes = int(describe.content["metrics"][P.NUM_EXAMPLES])
    assert num_scenes > 4
    assert dict(describe.content["config"]).keys() == {P.CITY}
    assert isinstance(describe.content["config"][P.CITY], str)
    fmin, fmax = describe.content["metrics"][P.FEATURE_MIN], describe.content["metrics"][P.FEATURE_MAX]
    complexity = _ask(context, P.COMPLEXITY, RecordDict({"config": ConfigRecord(
        {P.FEATURE_MIN: fmin, P.FEATURE_MAX: fmax, P.SCALE: 100})}))
    values = _ask(context, P.VALUES, RecordDict({"arrays": arrays, "config": ConfigRecord(
        {P.KEYS: "nll,au,loss", P.SERVER_ROUND: 1})}))
    train = _ask(context, P.TRAIN, RecordDict({"arrays": arrays, "config": ConfigRecord(
        {P.SERVER_ROUND: 1, P.SEED: 0})}))
    evaluate = _ask(context, P.EVALUATE, RecordDict({"arrays": arrays, "config": ConfigRecord({})}))

    for reply in (describe, complexity, values, train, evaluate):
        _audit_metrics(reply)
        if reply is not describe:
            assert not reply.content.config_records  # only the describe reply names the city
        if reply is not train:
            assert not reply.content.array_records  # weights leave only as a training update
            assert wire_bytes(reply.content) < SMALL
    assert set(values.content["metrics"]) == {P.CLIENT_ID, P.NUM_EXAMPLES, "nll", "au", "loss"}

    # the training update: exactly the model's tensors, same shapes and dtypes, nothing else
    update = train.content["arrays"]
    assert list(train.content.array_records) == ["arrays"]
    reference = model.state_dict()
    assert list(update.keys()) == list(reference.keys())
    for key, array in update.items():
        got = array.numpy()
        assert got.shape == tuple(reference[key].shape) and got.dtype == reference[key].numpy().dtype, key
        assert np.all(np.isfinite(got))
    assert model_bytes < wire_bytes(train.content) < model_bytes + PER_ARRAY * len(update) + SMALL
    assert set(train.content["metrics"]) == {P.CLIENT_ID, P.NUM_EXAMPLES, P.LOSS, P.DURATION}
