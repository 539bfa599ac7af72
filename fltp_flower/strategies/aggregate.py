"""Update validation and sample-weighted FedAvg over the selected clients (SPEC §3). Pure numpy, no Flower."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

Arrays = Mapping[str, np.ndarray]


def validate_update(update: Arrays, reference: Arrays, max_norm: float = 0.0) -> str | None:
    """Why `update` must not be aggregated, or None when it is fine.

    Checks: same keys as the global model, same shapes, floating arrays are floating and finite, and (when
    `max_norm` > 0) the L2 norm of the change (update − reference) over all float arrays is at most `max_norm`.
    """
    missing, extra = set(reference) - set(update), set(update) - set(reference)
    if missing or extra:
        return f"keys differ from the global model (missing {sorted(missing)[:3]}, extra {sorted(extra)[:3]})"
    sq = 0.0
    for key, ref in reference.items():
        arr = update[key]
        if arr.shape != ref.shape:
            return f"{key}: shape {tuple(arr.shape)} != {tuple(ref.shape)}"
        if np.issubdtype(ref.dtype, np.floating):
            if not np.issubdtype(arr.dtype, np.floating):
                return f"{key}: dtype {arr.dtype} is not floating"
            if not np.all(np.isfinite(arr)):
                return f"{key}: non-finite values"
            sq += float(np.sum((arr.astype(np.float64) - ref.astype(np.float64)) ** 2))
    if max_norm > 0 and np.sqrt(sq) > max_norm:
        return f"update norm {np.sqrt(sq):.3g} exceeds the bound {max_norm:.3g}"
    return None


def fedavg(updates: Sequence[Arrays], num_examples: Sequence[float], reference: Arrays) -> dict[str, np.ndarray]:
    """w = Σ_c (K_c / K̃) w_c over the given (already validated) updates; non-float arrays (integer buffers)
    are taken from `reference`, never averaged. Float arrays keep the reference dtype. `num_examples` may be
    any positive weights (Hájek: K_c / π_c)."""
    if not updates or len(updates) != len(num_examples):
        raise ValueError("fedavg needs one example count per update and at least one update")
    total = float(sum(num_examples))
    if total <= 0:
        raise ValueError(f"fedavg: total number of examples is {total}")
    out: dict[str, np.ndarray] = {}
    for key, ref in reference.items():
        if not np.issubdtype(ref.dtype, np.floating):
            out[key] = np.array(ref, copy=True)
            continue
        acc = np.zeros(ref.shape, dtype=np.float64)
        for update, k in zip(updates, num_examples, strict=True):
            acc += (float(k) / total) * update[key].astype(np.float64)
        out[key] = acc.astype(ref.dtype)
    return out
