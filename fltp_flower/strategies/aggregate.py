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
    for key, ref in reference.items():
        arr = update[key]
        if arr.shape != ref.shape:
            return f"{key}: shape {tuple(arr.shape)} != {tuple(ref.shape)}"
        if np.issubdtype(ref.dtype, np.floating):
            if not np.issubdtype(arr.dtype, np.floating):
                return f"{key}: dtype {arr.dtype} is not floating"
            if not np.all(np.isfinite(arr)):
                return f"{key}: non-finite values"
    if max_norm > 0 and (norm := update_norm(update, reference, float_arrays(reference))) > max_norm:
        return f"update norm {norm:.3g} exceeds the bound {max_norm:.3g}"
    return None


def fedavg(updates: Sequence[Arrays], num_examples: Sequence[float], reference: Arrays) -> dict[str, np.ndarray]:
    """w = Σ_c (K_c / K̃) w_c over the given (already validated) updates; non-float arrays (integer buffers)
    are taken from `reference`, never averaged. Float arrays keep the reference dtype. `num_examples` may be
    any positive weights (Hájek: K_c / π_c)."""
    keys = float_arrays(reference)
    return fedavg_flat([flatten(u, keys) for u in updates], num_examples, reference, keys)


def float_arrays(reference: Arrays) -> list[str]:
    """The names of the floating-point arrays of `reference`, in its order: what FedAvg averages."""
    return [key for key, ref in reference.items() if np.issubdtype(np.asarray(ref).dtype, np.floating)]


def update_norm(update: Arrays, reference: Arrays, keys: Sequence[str]) -> float:
    """‖update − reference‖₂ over the arrays `keys` (the float arrays): the size of one client's change, what DP's
    clipping norm and `max-update-norm` bound."""
    return float(np.sqrt(sum(float(np.sum((np.asarray(update[k], np.float64) - np.asarray(reference[k], np.float64))
                                          ** 2)) for k in keys)))


def flatten(update: Arrays, keys: Sequence[str]) -> np.ndarray:
    """(P,) the arrays `keys` of one update, raveled and concatenated in that order (their common dtype)."""
    return np.concatenate([np.asarray(update[key]).ravel() for key in keys]) if keys else np.zeros(0)


def fedavg_flat(flats: Sequence[np.ndarray], num_examples: Sequence[float], reference: Arrays,
                keys: Sequence[str]) -> dict[str, np.ndarray]:
    """`fedavg` of updates given as `flatten(update, keys)` vectors (P,), keys = `float_arrays(reference)`: one
    float64 accumulation over the flat vectors, the same per-element sums as array by array."""
    if not flats or len(flats) != len(num_examples):
        raise ValueError("fedavg needs one example count per update and at least one update")
    running = RunningFedAvg(reference, num_examples, keys)
    for flat, k in zip(flats, num_examples, strict=True):
        running.add(flat, k)
    return running.result()


class RunningFedAvg:
    """FedAvg folded one update at a time, in the order the updates are added (the caller's: client-id order), so
    that nothing but one float64 accumulator (P,) is held, however many clients train.

    `expected` are the weights of every update that may come (K_c, or K_c / π_c); each added update enters as
    (w_c / Σ expected) · x_c (x_c its flat vector), exactly `fedavg_flat`'s terms, so when all expected updates come the result is bit
    for bit `fedavg_flat` over them. When some never come, the sum is rescaled to the total weight of those that
    did (the same average, up to rounding)."""

    def __init__(self, reference: Arrays, expected: Sequence[float], keys: Sequence[str] | None = None) -> None:
        self.reference = reference
        self.keys = float_arrays(reference) if keys is None else list(keys)
        self.expected_total = float(sum(expected))
        if len(expected) and self.expected_total <= 0:  # none expected (nobody selected): nothing will be added
            raise ValueError(f"fedavg: total number of examples is {self.expected_total}")
        self.sizes = [int(np.asarray(reference[key]).size) for key in self.keys]
        self.acc = np.zeros(sum(self.sizes), dtype=np.float64)
        self._term = np.empty_like(self.acc)
        self.total = 0.0  # weight of the updates added so far
        self.count = 0

    def add(self, flat: np.ndarray, weight: float) -> None:
        """Fold one update, `flatten(update, keys)` (P,), with its weight."""
        self._term[:] = flat
        self._term *= float(weight) / self.expected_total
        self.acc += self._term
        self.total += weight
        self.count += 1

    def result(self) -> dict[str, np.ndarray]:
        """The averaged model: float arrays from the sum (reference dtypes), the others from `reference`."""
        if self.count == 0:
            raise ValueError("fedavg needs at least one update")
        acc = self.acc
        if float(self.total) != self.expected_total:  # some expected updates never came
            acc = acc * (self.expected_total / float(self.total))
        averaged = set(self.keys)
        out = {key: np.array(ref, copy=True) for key, ref in self.reference.items() if key not in averaged}
        offsets = np.cumsum([0, *self.sizes])
        for key, lo, hi in zip(self.keys, offsets[:-1], offsets[1:], strict=True):
            ref = np.asarray(self.reference[key])
            out[key] = acc[lo:hi].reshape(ref.shape).astype(ref.dtype)
        return {key: out[key] for key in self.reference}
