"""fltp_flower.wire: weights packed one Array per dtype are lossless, few objects, and bad packs are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord
from flwr.supercore.inflatable.inflatable_object import get_all_nested_objects

from fltp_flower import wire
from fltp_flower.models.registry import model_family


def _mixed() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"a.weight": rng.normal(size=(3, 4)).astype(np.float32), "steps": np.array(7, dtype=np.int64),
            "b.bias": rng.normal(size=5).astype(np.float32), "empty": np.zeros((0, 2), np.float32),
            "c.double": rng.normal(size=(2, 2, 2)), "mask": np.array([1, 0, 1], dtype=np.int64)}


def test_pack_round_trips_names_order_shapes_dtypes_and_bytes() -> None:
    arrays = _mixed()
    back = wire.unpack(wire.pack(arrays))
    assert list(back) == list(arrays)
    for name, a in arrays.items():
        assert back[name].dtype == a.dtype and back[name].shape == a.shape and back[name].tobytes() == a.tobytes()


def test_a_hivt_message_is_a_few_objects_instead_of_one_per_tensor() -> None:
    state = {k: v.numpy() for k, v in model_family("hivt-64").build(dropout=0.1).state_dict().items()}
    plain = ArrayRecord({k: Array(v) for k, v in state.items()})
    packed = wire.pack(state)
    assert len(get_all_nested_objects(plain)) > 200 and len(get_all_nested_objects(packed)) <= 5
    assert all(np.array_equal(wire.unpack(packed)[k], v) for k, v in state.items())


def test_plain_records_are_read_and_answered_in_their_own_form() -> None:
    arrays = _mixed()
    plain = ArrayRecord({k: Array(v) for k, v in arrays.items()})
    assert not wire.is_packed(plain) and list(wire.unpack(plain)) == list(arrays)
    assert not wire.is_packed(wire.pack_like(arrays, plain))
    assert wire.is_packed(wire.pack_like(arrays, wire.pack(arrays)))


def _with(record: ArrayRecord, key: str, value: np.ndarray) -> ArrayRecord:
    items = {k: v for k, v in record.items()}
    items[key] = Array(value)
    return ArrayRecord(items)


def test_bad_packs_are_refused_with_the_reason() -> None:
    packed = wire.pack(_mixed())
    f32 = wire.PACKED_PREFIX + np.dtype(np.float32).str
    short = packed[f32].numpy()[:-1]
    with pytest.raises(wire.WireError, match="ends at"):
        wire.unpack(_with(packed, f32, short))
    with pytest.raises(wire.WireError, match="longer than its layout"):
        wire.unpack(_with(packed, f32, np.concatenate([packed[f32].numpy(), np.zeros(2, np.float32)])))
    with pytest.raises(wire.WireError, match="unreadable array layout"):
        wire.unpack(_with(packed, wire.LAYOUT_KEY, np.frombuffer(b"not json", np.uint8).copy()))
    layout = json.loads(packed[wire.LAYOUT_KEY].numpy().tobytes())
    layout[0][2] = np.dtype(np.float16).str  # a dtype with no data
    with pytest.raises(wire.WireError, match="no packed"):
        wire.unpack(_with(packed, wire.LAYOUT_KEY, np.frombuffer(json.dumps(layout).encode(), np.uint8).copy()))
