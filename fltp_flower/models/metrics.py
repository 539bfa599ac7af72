"""Forecasting metrics of the target agent (SPEC §2) and their accumulator.

Inputs for S scenes: loc [S, K, T, 2] mode locations μ, scale [S, K, T, 2] Laplace scales b > 0,
prob [S, K] mode probabilities π (already softmaxed), y [S, T, 2] ground truth, valid [S, T] bool (optional;
all True when omitted, as in Argoverse v1). Every per-scene function returns an [S] tensor.

Conventions: "endpoint" is the last valid step of each scene; averages over time run over the valid steps;
argmin ties take the lowest mode index (torch.argmin's documented behaviour); a scene with no valid step
raises ValueError (there is nothing to score, and silently dropping it would skew averages).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch

MISS_THRESHOLD_M = 2.0  # a miss is minFDE strictly greater than this
METRIC_NAMES = ("minADE", "minFDE", "MR", "NLL", "brierMinFDE", "AU")
STRATA = ("E", "M", "H")


def _valid_mask(y: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """[S, T] bool; ValueError when a scene has no valid step."""
    mask = torch.ones(y.shape[:2], dtype=torch.bool, device=y.device) if valid is None else valid.bool()
    if mask.shape != y.shape[:2]:
        raise ValueError(f"valid has shape {tuple(mask.shape)}, expected {tuple(y.shape[:2])}")
    if not bool(mask.any(dim=1).all()):
        raise ValueError("a scene has no valid step")
    return mask


def _check(loc: torch.Tensor, y: torch.Tensor) -> None:
    if loc.dim() != 4 or loc.shape[-1] != 2 or y.shape != (loc.shape[0], loc.shape[2], 2):
        raise ValueError(f"expected loc [S,K,T,2] and y [S,T,2], got {tuple(loc.shape)} and {tuple(y.shape)}")


def _last_valid_index(mask: torch.Tensor) -> torch.Tensor:
    """[S] index of the last True step of each row of `mask` [S, T]."""
    steps = torch.arange(mask.shape[1], device=mask.device).expand_as(mask)
    return torch.where(mask, steps, -1).max(dim=1).values


def _step_errors(loc: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """[S, K, T] L2 distance of every mode to the ground truth at every step."""
    return torch.linalg.vector_norm(loc - y.unsqueeze(1), dim=-1)


def _endpoint_errors(loc: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[S, K] L2 error of every mode at the scene's last valid step."""
    last = _last_valid_index(mask)
    errors = _step_errors(loc, y)
    return errors.gather(2, last.view(-1, 1, 1).expand(-1, errors.shape[1], 1)).squeeze(2)


def _pick(x: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
    """x [S, K, ...] at mode [S] -> [S, ...]."""
    return x[torch.arange(x.shape[0], device=x.device), mode]


def best_mode_endpoint(loc: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """f_e [S] (int64): the mode with the smallest endpoint error (at the last valid step)."""
    _check(loc, y)
    return _endpoint_errors(loc, y, _valid_mask(y, valid)).argmin(dim=1)


def best_mode_trajectory(
    loc: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """f_best [S] (int64): the mode with the smallest sum of L2 errors over the valid steps."""
    _check(loc, y)
    mask = _valid_mask(y, valid)
    return (_step_errors(loc, y) * mask.unsqueeze(1)).sum(dim=2).argmin(dim=1)


def min_ade(loc: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """[S] mean L2 error over the valid steps of mode f_e."""
    mask = _valid_mask(y, valid)
    errors = _pick(_step_errors(loc, y), best_mode_endpoint(loc, y, mask))
    return (errors * mask).sum(dim=1) / mask.sum(dim=1)


def min_fde(loc: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """[S] endpoint L2 error of mode f_e."""
    _check(loc, y)
    return _endpoint_errors(loc, y, _valid_mask(y, valid)).min(dim=1).values


def miss_rate(
    loc: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None, threshold: float = MISS_THRESHOLD_M
) -> torch.Tensor:
    """[S] 1.0 where minFDE > threshold (strictly), else 0.0."""
    return (min_fde(loc, y, valid) > threshold).to(loc.dtype)


def brier_min_fde(
    loc: torch.Tensor, prob: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """[S] minFDE + (1 - π_{f_e})²."""
    mode = best_mode_endpoint(loc, y, valid)
    return min_fde(loc, y, valid) + (1.0 - _pick(prob, mode)) ** 2


def nll(
    loc: torch.Tensor, scale: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """[S] Laplace NLL of mode f_best: mean over valid steps of Σ_{x,y} log(2b) + |y - μ| / b."""
    mask = _valid_mask(y, valid)
    mode = best_mode_trajectory(loc, y, mask)
    mu, b = _pick(loc, mode), _pick(scale, mode)
    per_step = (torch.log(2.0 * b) + (y - mu).abs() / b).sum(dim=-1)
    return (per_step * mask).sum(dim=1) / mask.sum(dim=1)


def aleatoric_uncertainty(
    loc: torch.Tensor, scale: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """[S] AU of mode f_best: mean over valid steps of ½ (b_x + b_y)."""
    mask = _valid_mask(y, valid)
    b = _pick(scale, best_mode_trajectory(loc, y, mask))
    return (b.mean(dim=-1) * mask).sum(dim=1) / mask.sum(dim=1)


def per_scene_metrics(
    loc: torch.Tensor,
    scale: torch.Tensor,
    prob: torch.Tensor,
    y: torch.Tensor,
    valid: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Every metric of METRIC_NAMES as an [S] tensor."""
    if scale.shape != loc.shape or prob.shape != loc.shape[:2]:
        raise ValueError(
            f"scale {tuple(scale.shape)} / prob {tuple(prob.shape)} do not match loc {tuple(loc.shape)}"
        )
    return {
        "minADE": min_ade(loc, y, valid),
        "minFDE": min_fde(loc, y, valid),
        "MR": miss_rate(loc, y, valid),
        "NLL": nll(loc, scale, y, valid),
        "brierMinFDE": brier_min_fde(loc, prob, y, valid),
        "AU": aleatoric_uncertainty(loc, scale, y, valid),
    }


@dataclass
class MetricSums:
    """Running sums and counts of the per-scene metrics, overall and per stratum ("E", "M", "H").

    `compute()` gives the scene averages: keys METRIC_NAMES and "<metric>/<stratum>" for every stratum seen.
    """

    sums: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    def update(
        self,
        loc: torch.Tensor,
        scale: torch.Tensor,
        prob: torch.Tensor,
        y: torch.Tensor,
        valid: torch.Tensor | None = None,
        strata: Sequence[str] | None = None,
    ) -> None:
        """Add S scenes; `strata` (length S) names each scene's stratum."""
        values = per_scene_metrics(
            loc.detach(), scale.detach(), prob.detach(), y.detach(), None if valid is None else valid.detach()
        )
        if strata is not None and len(strata) != loc.shape[0]:
            raise ValueError(f"strata has {len(strata)} entries for {loc.shape[0]} scenes")
        for name, per_scene in values.items():
            column = per_scene.double().cpu().tolist()
            self._add(name, sum(column), len(column))
            for stratum in sorted(set(strata or ())):
                self._add(
                    f"{name}/{stratum}",
                    sum(v for v, s in zip(column, strata) if s == stratum),
                    sum(1 for s in strata if s == stratum),
                )

    def _add(self, key: str, total: float, count: int) -> None:
        self.sums[key] = self.sums.get(key, 0.0) + float(total)
        self.counts[key] = self.counts.get(key, 0) + int(count)

    def merge(self, other: MetricSums) -> MetricSums:
        """A new accumulator holding both."""
        out = MetricSums(dict(self.sums), dict(self.counts))
        for key, total in other.sums.items():
            out._add(key, total, other.counts[key])
        return out

    @property
    def num_scenes(self) -> int:
        return self.counts.get("minADE", 0)

    def compute(self) -> dict[str, float]:
        """Scene averages; ValueError when no scene was added."""
        if self.num_scenes == 0:
            raise ValueError("MetricSums.compute() before any scene was added")
        return {key: self.sums[key] / self.counts[key] for key in self._ordered_keys()}

    def _ordered_keys(self) -> list[str]:
        def key(name: str) -> tuple[int, str, int, str]:
            metric, _, stratum = name.partition("/")
            rank = 0 if not stratum else 1 + (STRATA.index(stratum) if stratum in STRATA else len(STRATA))
            return (rank, stratum, METRIC_NAMES.index(metric), name)

        return sorted(self.sums, key=key)

    def selection_values(self) -> dict[str, float]:
        """The client's FLTP-NLL / FLTP-AU selection values v_c: {"nll": mean NLL, "au": mean AU}."""
        averages = self.compute()
        return {"nll": averages["NLL"], "au": averages["AU"]}

    def state(self) -> Mapping[str, Mapping[str, float]]:
        """Plain sums and counts (to send or store)."""
        return {"sums": dict(self.sums), "counts": {k: float(v) for k, v in self.counts.items()}}
