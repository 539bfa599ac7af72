"""Sample-weighted FedAvg over the selected clients and update validation (SPEC §3)."""

from __future__ import annotations

import numpy as np
import pytest

from fltp_flower.strategies.aggregate import (
    RunningFedAvg,
    fedavg,
    flatten,
    float_arrays,
    update_norm,
    validate_update,
)

REF = {"w": np.zeros((2, 2), np.float32), "b": np.zeros(3, np.float32), "steps": np.array([7], np.int64)}


def test_fedavg_weights_by_examples_and_keeps_integer_buffers() -> None:
    a = {"w": np.ones((2, 2), np.float32), "b": np.full(3, 4.0, np.float32), "steps": np.array([1], np.int64)}
    b = {"w": np.full((2, 2), 3.0, np.float32), "b": np.zeros(3, np.float32), "steps": np.array([2], np.int64)}
    out = fedavg([a, b], [10, 30], REF)
    np.testing.assert_allclose(out["w"], 0.25 * 1.0 + 0.75 * 3.0)  # K_c / K~ = 10/40, 30/40
    np.testing.assert_allclose(out["b"], 1.0)
    assert out["steps"].tolist() == [7] and out["steps"].dtype == np.int64  # from the global model
    assert out["w"].dtype == np.float32


def test_fedavg_of_one_client_is_that_client() -> None:
    a = {"w": np.arange(4, dtype=np.float32).reshape(2, 2), "b": np.ones(3, np.float32), "steps": REF["steps"]}
    np.testing.assert_array_equal(fedavg([a], [5], REF)["w"], a["w"])


def test_fedavg_rejects_bad_counts() -> None:
    with pytest.raises(ValueError):
        fedavg([], [], REF)
    with pytest.raises(ValueError):
        fedavg([REF], [0], REF)


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (lambda u: u.pop("b"), "keys differ"),
        (lambda u: u.update(extra=np.zeros(1)), "keys differ"),
        (lambda u: u.update(w=np.zeros((2, 3), np.float32)), "shape"),
        (lambda u: u.update(w=np.full((2, 2), np.nan, np.float32)), "non-finite"),
        (lambda u: u.update(b=np.array([0, np.inf, 0], np.float32)), "non-finite"),
        (lambda u: u.update(w=np.zeros((2, 2), np.int32)), "not floating"),
    ],
)
def test_validate_update_rejects(change, reason: str) -> None:
    update = {k: v.copy() for k, v in REF.items()}
    change(update)
    assert reason in (validate_update(update, REF) or "")


def test_validate_update_norm_bound() -> None:
    update = {k: v.copy() for k, v in REF.items()}
    update["w"] = np.full((2, 2), 1.0, np.float32)  # change norm = 2
    assert validate_update(update, REF, max_norm=3.0) is None
    assert "exceeds the bound" in (validate_update(update, REF, max_norm=1.5) or "")
    assert validate_update(update, REF) is None


def test_update_norm_is_the_l2_norm_of_the_float_change_only() -> None:
    update = {"w": np.full((2, 2), 1.5, np.float32), "b": np.array([0.0, -2.0, 0.0], np.float32),
              "steps": np.array([1007], np.int64)}  # an integer buffer's change does not count
    assert update_norm(update, REF, float_arrays(REF)) == pytest.approx(np.sqrt(4 * 1.5**2 + 2.0**2))
    assert update_norm(REF, REF, float_arrays(REF)) == 0.0


def test_fedavg_equals_the_per_array_formula_bit_for_bit() -> None:
    """The flat float64 accumulation gives exactly Σ_c (K_c / K̃) · float64(w_c) per array, cast back to its dtype,
    over mixed shapes and float dtypes (integer buffers from the reference)."""
    rng = np.random.default_rng(3)
    shapes = {"a": ((3, 5), np.float32), "b": ((7,), np.float64), "c": ((), np.float32), "n": ((2,), np.int64),
              "d": ((4, 1, 2), np.float32)}
    ref = {k: rng.normal(size=s).astype(t) for k, (s, t) in shapes.items()}
    updates = [{k: (rng.normal(size=s) * 10.0 ** rng.integers(-6, 3)).astype(t) for k, (s, t) in shapes.items()}
               for _ in range(9)]
    counts = [int(x) for x in rng.integers(1, 50, 9)]
    out = fedavg(updates, counts, ref)
    total = float(sum(counts))
    assert list(out) == list(ref)
    for key, r in ref.items():
        if key == "n":
            np.testing.assert_array_equal(out[key], r)
            continue
        acc = np.zeros(r.shape, np.float64)
        for u, k in zip(updates, counts, strict=True):
            acc += (float(k) / total) * u[key].astype(np.float64)
        assert out[key].dtype == r.dtype and out[key].shape == r.shape
        assert out[key].tobytes() == acc.astype(r.dtype).tobytes(), key


def test_running_fedavg_holds_one_accumulator_and_matches_fedavg() -> None:
    """Folded one update at a time: bit for bit `fedavg` when every expected update came (weights K_c or Hájek
    floats); when some never came, the average of those that did (up to rounding), not a shrunken sum."""
    rng = np.random.default_rng(5)
    ref = {"a": rng.normal(size=(4, 3)).astype(np.float32), "n": np.array([3], np.int64),
           "b": rng.normal(size=5).astype(np.float32)}
    keys = float_arrays(ref)
    updates = [{k: (v + rng.normal(size=v.shape)).astype(v.dtype) for k, v in ref.items()} for _ in range(7)]
    for weights in ([int(x) for x in rng.integers(1, 40, 7)], [float(x) for x in rng.uniform(1, 90, 7)]):
        running = RunningFedAvg(ref, weights, keys)
        for u, w in zip(updates, weights, strict=True):
            running.add(flatten(u, keys), w)
        assert running.acc.shape == (17,)  # one float64 vector, the size of the float arrays
        out, expected = running.result(), fedavg(updates, weights, ref)
        assert all(out[k].tobytes() == expected[k].tobytes() for k in ref)
        partial = RunningFedAvg(ref, weights, keys)  # clients 2 and 5 never reply
        kept = [i for i in range(7) if i not in (2, 5)]
        for i in kept:
            partial.add(flatten(updates[i], keys), weights[i])
        got, want = partial.result(), fedavg([updates[i] for i in kept], [weights[i] for i in kept], ref)
        for k in ("a", "b"):
            np.testing.assert_allclose(got[k], want[k], rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(got["n"], ref["n"])
    with pytest.raises(ValueError, match="at least one update"):
        RunningFedAvg(ref, [3.0], keys).result()
    with pytest.raises(ValueError, match="total number of examples"):
        RunningFedAvg(ref, [0], keys)
    with pytest.raises(ValueError, match="at least one update"):  # nobody selected: nothing expected or added
        RunningFedAvg(ref, [], keys).result()
