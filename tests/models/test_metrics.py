"""Metrics on tiny hand-worked cases (K = 2 or 3, T = 3) and the accumulator's averages."""

from __future__ import annotations

import math

import pytest
import torch

from fltp_flower.models.metrics import (
    MetricSums,
    aleatoric_uncertainty,
    best_mode_endpoint,
    best_mode_trajectory,
    brier_min_fde,
    min_ade,
    min_fde,
    miss_rate,
    nll,
    per_scene_metrics,
)

T64 = torch.float64


def _case_a() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """y runs along x. Mode 0: errors (0, 0, 1.5) -> endpoint 1.5, sum 1.5. Mode 1: errors (1, 1, 1) ->
    endpoint 1, sum 3. So f_e = 1 but f_best = 0. Mode 0 scales b_x = 1, b_y = 0.5; mode 1 all 2."""
    y = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]], dtype=T64)
    mode0 = [[0.0, 0.0], [1.0, 0.0], [2.0, 1.5]]
    mode1 = [[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]]
    loc = torch.tensor([[mode0, mode1]], dtype=T64)
    scale = torch.stack([torch.tensor([[1.0, 0.5]] * 3, dtype=T64), torch.full((3, 2), 2.0, dtype=T64)])[None]
    prob = torch.tensor([[0.3, 0.7]], dtype=T64)
    return loc, scale, prob, y


def test_endpoint_and_trajectory_best_modes_differ() -> None:
    loc, scale, prob, y = _case_a()
    assert best_mode_endpoint(loc, y).tolist() == [1]
    assert best_mode_trajectory(loc, y).tolist() == [0]
    # minADE / minFDE use f_e = mode 1: errors 1, 1, 1
    assert min_ade(loc, y).item() == pytest.approx(1.0)
    assert min_fde(loc, y).item() == pytest.approx(1.0)
    assert brier_min_fde(loc, prob, y).item() == pytest.approx(1.0 + (1 - 0.7) ** 2)
    # NLL uses f_best = mode 0: per step log(2*1) + log(2*0.5) = log 2, plus |err|/b = 0, 0, 1.5/0.5
    assert nll(loc, scale, y).item() == pytest.approx(math.log(2.0) + 3.0 / 3)
    # AU of mode 0: ½ (1 + 0.5) at every step
    assert aleatoric_uncertainty(loc, scale, y).item() == pytest.approx(0.75)


def test_endpoint_tie_takes_lowest_mode_index() -> None:
    y = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    ends = [[2.0, 1.0], [2.0, -1.0], [3.0, 0.0]]  # all at distance 1 from (2, 0)
    loc = torch.tensor([[[[0.0, 0.0], [1.0, 0.0], e] for e in ends]])
    assert best_mode_endpoint(loc, y).tolist() == [0]
    assert best_mode_trajectory(loc, y).tolist() == [0]
    # a tie between modes 1 and 2 only: mode 0 moved farther away
    loc[0, 0, 2] = torch.tensor([2.0, 5.0])
    assert best_mode_endpoint(loc, y).tolist() == [1]


def test_invalid_steps_are_excluded() -> None:
    loc, scale, prob, y = _case_a()
    y[0, 2] = torch.tensor([1e6, -1e6], dtype=T64)  # garbage at the invalid step
    valid = torch.tensor([[True, True, False]])
    # endpoint = step 1: mode 0 error 0, mode 1 error 1 -> f_e = 0; trajectory sums 0 vs 2 -> f_best = 0
    assert best_mode_endpoint(loc, y, valid).tolist() == [0]
    assert best_mode_trajectory(loc, y, valid).tolist() == [0]
    assert min_ade(loc, y, valid).item() == pytest.approx(0.0)
    assert min_fde(loc, y, valid).item() == pytest.approx(0.0)
    assert brier_min_fde(loc, prob, y, valid).item() == pytest.approx((1 - 0.3) ** 2)
    assert nll(loc, scale, y, valid).item() == pytest.approx(math.log(2.0))  # two steps, zero error
    assert aleatoric_uncertainty(loc, scale, y, valid).item() == pytest.approx(0.75)


def test_min_ade_averages_over_valid_steps_only() -> None:
    y = torch.zeros(1, 3, 2)
    loc = torch.tensor([[[[3.0, 0.0], [0.0, 4.0], [0.0, 0.0]]]])  # errors 3, 4, 0
    assert min_ade(loc, y).item() == pytest.approx(7.0 / 3)
    # steps 0 and 1 valid: endpoint is step 1 (error 4), mean (3 + 4) / 2
    valid = torch.tensor([[True, True, False]])
    assert min_ade(loc, y, valid).item() == pytest.approx(3.5)
    assert min_fde(loc, y, valid).item() == pytest.approx(4.0)


def test_miss_rate_threshold_is_strict() -> None:
    y = torch.zeros(3, 3, 2, dtype=T64)
    loc = torch.zeros(3, 1, 3, 2, dtype=T64)
    loc[0, 0, 2] = torch.tensor([2.0, 0.0])  # exactly 2.0 m: not a miss
    loc[1, 0, 2] = torch.tensor([0.0, -2.001])  # a miss
    loc[2, 0, 2] = torch.tensor([1.0, 1.0])  # sqrt 2: not a miss
    assert miss_rate(loc, y).tolist() == [0.0, 1.0, 0.0]


def test_scene_without_valid_step_raises() -> None:
    loc, _scale, _prob, y = _case_a()
    with pytest.raises(ValueError, match="no valid step"):
        min_ade(loc, y, torch.zeros(1, 3, dtype=torch.bool))


def test_shape_mismatch_raises() -> None:
    loc, scale, prob, y = _case_a()
    with pytest.raises(ValueError):
        min_fde(loc, y[:, :2])
    with pytest.raises(ValueError):
        per_scene_metrics(loc, scale[:, :1], prob, y)


def _random_batch(seed: int, scenes: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    loc = torch.randn(scenes, 3, 5, 2, generator=g, dtype=T64) * 3
    scale = torch.rand(scenes, 3, 5, 2, generator=g, dtype=T64) + 0.1
    prob = torch.softmax(torch.randn(scenes, 3, generator=g, dtype=T64), dim=-1)
    y = torch.randn(scenes, 5, 2, generator=g, dtype=T64) * 3
    valid = torch.rand(scenes, 5, generator=g) > 0.3
    valid[:, 0] = True
    return loc, scale, prob, y, valid


def test_accumulator_averages_equal_mean_of_per_scene_values() -> None:
    loc, scale, prob, y, valid = _random_batch(0, 9)
    strata = ["E", "H", "M", "H", "H", "E", "M", "M", "H"]
    per_scene = per_scene_metrics(loc, scale, prob, y, valid)
    sums = MetricSums()
    sums.update(loc[:4], scale[:4], prob[:4], y[:4], valid[:4], strata=strata[:4])
    rest = MetricSums()
    rest.update(loc[4:], scale[4:], prob[4:], y[4:], valid[4:], strata=strata[4:])
    result = sums.merge(rest).compute()
    assert sums.merge(rest).num_scenes == 9
    for name, values in per_scene.items():
        assert result[name] == pytest.approx(values.mean().item())
        for stratum in "EMH":
            rows = [i for i, s in enumerate(strata) if s == stratum]
            assert result[f"{name}/{stratum}"] == pytest.approx(values[rows].mean().item())
    assert set(result) == {f"{n}{s}" for n in per_scene for s in ("", "/E", "/M", "/H")}


def test_selection_values_and_empty_accumulator() -> None:
    with pytest.raises(ValueError):
        MetricSums().compute()
    loc, scale, prob, y, valid = _random_batch(1, 4)
    sums = MetricSums()
    sums.update(loc, scale, prob, y, valid)
    values = sums.selection_values()
    assert values["nll"] == pytest.approx(nll(loc, scale, y, valid).mean().item())
    assert values["au"] == pytest.approx(aleatoric_uncertainty(loc, scale, y, valid).mean().item())
    assert not any("/" in key for key in sums.compute())
