"""Model weights on the wire: one Array per dtype instead of one per tensor.

Flower moves every Array of a message as its own object (a request per object on each hop: ServerApp →
SuperLink → SuperNode → ClientApp and back), so a HiVT-64 state dict of 275 tensors costs 217 object transfers
per message per hop, and a node that asks for an object before it has arrived waits out Flower's 1 s backoff.
`pack` concatenates the tensors of each dtype into one 1-D Array and adds the layout (names, shapes, dtypes, in
order) as a small uint8 Array, so a message carries 3–4 objects. Lossless: `unpack(pack(a))` has the same
names, shapes, dtypes and bytes as `a`. `unpack` also takes a plain ArrayRecord (one Array per tensor), so a
receiver accepts both forms; `pack_like` answers in the form it was sent.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

import numpy as np
from flwr.app import Array, ArrayRecord

LAYOUT_KEY = "fltp.layout"
PACKED_PREFIX = "fltp.packed."


class WireError(ValueError):
    """A packed ArrayRecord whose layout does not match its data."""


def is_packed(record: ArrayRecord) -> bool:
    return LAYOUT_KEY in record


def pack(arrays: Mapping[str, np.ndarray]) -> ArrayRecord:
    """{name: array} (any shapes and dtypes, in order) -> ArrayRecord of one 1-D Array per dtype + the layout."""
    layout = [[name, list(np.shape(a)), np.asarray(a).dtype.str] for name, a in arrays.items()]
    groups: dict[str, list[np.ndarray]] = {}
    for name, _shape, dtype in layout:
        groups.setdefault(dtype, []).append(np.ascontiguousarray(arrays[name]).reshape(-1))
    record = {LAYOUT_KEY: Array(np.frombuffer(json.dumps(layout).encode(), dtype=np.uint8).copy())}
    for dtype, parts in groups.items():
        record[PACKED_PREFIX + dtype] = Array(np.concatenate(parts) if parts else np.zeros(0, dtype=dtype))
    return ArrayRecord(record)  # type: ignore[arg-type]


def unpack(record: ArrayRecord) -> dict[str, np.ndarray]:
    """The {name: array} that `pack` was given (or the arrays of a plain ArrayRecord). WireError when a packed
    record's layout and data disagree (missing dtype group, wrong total size, unreadable layout)."""
    if not is_packed(record):
        return {k: v.numpy() for k, v in record.items()}
    try:
        layout = json.loads(record[LAYOUT_KEY].numpy().tobytes().decode())
        entries = [(str(n), tuple(int(d) for d in s), np.dtype(t)) for n, s, t in layout]
    except (ValueError, TypeError, UnicodeDecodeError) as exc:
        raise WireError(f"unreadable array layout: {exc}") from None
    flat = {k[len(PACKED_PREFIX):]: v.numpy() for k, v in record.items() if k.startswith(PACKED_PREFIX)}
    offsets = dict.fromkeys(flat, 0)
    out: dict[str, np.ndarray] = {}
    for name, shape, dtype in entries:
        data = flat.get(dtype.str)
        if data is None or data.dtype != dtype:
            raise WireError(f"{name}: no packed {dtype} data")
        size = int(np.prod(shape, dtype=np.int64))
        start = offsets[dtype.str]
        if start + size > data.size:
            raise WireError(f"{name}: packed {dtype} data ends at {data.size}, layout needs {start + size}")
        out[name] = data[start:start + size].reshape(shape)
        offsets[dtype.str] = start + size
    extra = {d: flat[d].size - n for d, n in offsets.items() if flat[d].size != n}
    if extra:
        raise WireError(f"packed data longer than its layout by {extra}")
    return out


def pack_like(arrays: Mapping[str, np.ndarray], sent: ArrayRecord) -> ArrayRecord:
    """`arrays` in the form of `sent`: packed when it was packed, else one Array per tensor."""
    return pack(arrays) if is_packed(sent) else ArrayRecord({k: Array(np.asarray(v)) for k, v in arrays.items()})
