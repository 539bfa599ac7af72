"""Frame transforms and relative edge features shared by the HPNet map encoder and backbone.

A "frame" is (position (..., 2), heading (...)): local = R(−heading) (p − position).
"""

from __future__ import annotations

import math

import torch


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Angles mapped into [−π, π)."""
    return -math.pi + (angle + math.pi) % (2 * math.pi)


def angle_and_length(vectors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 2) vectors -> (length (...), angle (...)) with angle = atan2(y, x); 0 for a zero vector.

    Adding +0.0 turns a signed −0.0 into +0.0, so atan2(−0, −0) = −π cannot appear for coincident points.
    """
    return torch.linalg.vector_norm(vectors, dim=-1), torch.atan2(vectors[..., 1] + 0.0, vectors[..., 0] + 0.0)


def to_local(points: torch.Tensor, position: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Points (..., 2) into the frames (position (..., 2), heading (...)) (broadcast elementwise)."""
    d = points - position
    cos, sin = torch.cos(heading), torch.sin(heading)
    return torch.stack([cos * d[..., 0] + sin * d[..., 1], -sin * d[..., 0] + cos * d[..., 1]], dim=-1)


def rotate(vectors: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Vectors (..., 2) rotated counter-clockwise by `angle` (...)."""
    cos, sin = torch.cos(angle), torch.sin(angle)
    return torch.stack(
        [cos * vectors[..., 0] - sin * vectors[..., 1], sin * vectors[..., 0] + cos * vectors[..., 1]], dim=-1
    )


def traj_to_local(traj: torch.Tensor, position: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Trajectories (..., F, 2) into the frames (position (..., 2), heading (...))."""
    return rotate(traj - position.unsqueeze(-2), -heading.unsqueeze(-1))


def traj_to_global(traj: torch.Tensor, position: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Inverse of `traj_to_local`."""
    return rotate(traj, heading.unsqueeze(-1)) + position.unsqueeze(-2)


STABLE_ANGLE_CUT_EPS = 1e-3  # rad: the `angle_cut_eps` of the named option (HPNetConfig, "hpnet-stable-cut")


def _shift_cut(angle: torch.Tensor, eps: float) -> torch.Tensor:
    """With eps > 0, angles in [−π, π] moved into [−π + ε, π + ε): the branch cut leaves the exact ±π direction.
    eps = 0 returns `angle` unchanged (the official maths).

    In the official features the previous step of a track lies exactly behind the current one (the heading
    is that displacement's direction), as do collinear centerline vectors and antiparallel lanes; there
    atan2 / wrapping returns +π or −π by float rounding, which breaks rotation invariance. With eps it is +π.
    """
    if eps <= 0.0:
        return angle
    return torch.where(angle < -math.pi + eps, angle + 2 * math.pi, angle)


def relative_features(
    src_pos: torch.Tensor, src_heading: torch.Tensor, dst_pos: torch.Tensor, dst_heading: torch.Tensor,
    cut_eps: float = 0.0,
) -> torch.Tensor:
    """[distance, angle, relative heading] of each source seen from its destination's frame: (E, 3).

    As the official; with `cut_eps` > 0 both angles use the shifted branch cut of `_shift_cut` (the named
    option `angle_cut_eps`, a documented deviation).
    """
    length, theta = angle_and_length(to_local(src_pos, dst_pos, dst_heading))
    return torch.stack([length, _shift_cut(theta, cut_eps), _shift_cut(wrap_angle(src_heading - dst_heading),
                                                                        cut_eps)], dim=-1)


def block_pairs(src_ptr: torch.Tensor, dst_ptr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Every (source, destination) pair inside the same scene of a batch.

    src_ptr, dst_ptr: (B + 1,) cumulative node counts per scene. Returns (src (P,), dst (P,)) long,
    P = Σ_b n_src_b · n_dst_b, ordered by scene, then source, then destination.
    """
    n_src = src_ptr[1:] - src_ptr[:-1]
    n_dst = dst_ptr[1:] - dst_ptr[:-1]
    per_scene = n_src * n_dst
    total = int(per_scene.sum())
    scene = torch.repeat_interleave(torch.arange(n_src.numel(), device=src_ptr.device), per_scene)
    start = torch.cumsum(per_scene, 0) - per_scene
    offset = torch.arange(total, device=src_ptr.device) - start[scene]
    width = n_dst[scene]
    return src_ptr[scene] + offset // width, dst_ptr[scene] + offset % width
