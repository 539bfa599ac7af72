"""Plane curves for road centerlines: chains of straight pieces and circular arcs (tangent-continuous, C1).

A `Curve` is parameterised by arc length s in [0, length] and evaluates points and unit tangents exactly
(no sampling error), so lanes offset along the normal at the same s stay exactly one lane width apart.
Constructors: `Curve.line`, `Curve.arc` (a bend between two points), `Curve.circle` (part of a circle, for
roundabout rings), `Curve.through` (a polyline through waypoints with circular fillets) and
`Curve.chain` (pieces of given length and curvature from a start pose, e.g. the keyhole of a U-turn).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

_EPS = 1e-12


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def left_normal(t: np.ndarray) -> np.ndarray:
    """Rotate (..., 2) vectors by +90 degrees."""
    return np.stack([-t[..., 1], t[..., 0]], axis=-1)


def wrap(angle: float) -> float:
    """Angle in (-pi, pi]."""
    return float(np.angle(np.exp(1j * angle)))


@dataclass(frozen=True)
class _Pieces:
    """Pieces of constant curvature laid end to end: start s, start point, start heading, curvature."""

    s0: np.ndarray  # (K,) start arc length of each piece
    p0: np.ndarray  # (K, 2)
    h0: np.ndarray  # (K,)
    k: np.ndarray  # (K,) signed curvature, + turns left
    length: float

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        i = np.clip(np.searchsorted(self.s0, s, side="right") - 1, 0, len(self.s0) - 1)
        t, h0, k, p0 = s - self.s0[i], self.h0[i], self.k[i], self.p0[i]
        h = h0 + k * t
        straight = np.abs(k) < _EPS
        safe = np.where(straight, 1.0, k)
        dx = np.where(straight, t * np.cos(h0), (np.sin(h) - np.sin(h0)) / safe)
        dy = np.where(straight, t * np.sin(h0), (np.cos(h0) - np.cos(h)) / safe)
        return p0 + np.stack([dx, dy], axis=-1), np.stack([np.cos(h), np.sin(h)], axis=-1)


def _build(p0: np.ndarray, h0: float, pieces: Sequence[tuple[float, float]]) -> _Pieces:
    """Chain pieces (length, curvature) from pose (p0, h0)."""
    pieces = [(float(n), float(k)) for n, k in pieces if n > 1e-9]
    s0, starts, heads, ks = [], [], [], []
    s, p, h = 0.0, np.asarray(p0, dtype=np.float64), float(h0)
    for n, k in pieces:
        s0.append(s)
        starts.append(p)
        heads.append(h)
        ks.append(k)
        tmp = _Pieces(np.array([0.0]), p[None], np.array([h]), np.array([k]), n)
        end, _ = tmp.at(np.array([n]))
        p, h, s = end[0], h + k * n, s + n
    return _Pieces(np.array(s0), np.array(starts).reshape(-1, 2), np.array(heads), np.array(ks), s)


class Curve:
    """A C1 curve parameterised by arc length; `sub` and `reversed` give views of part of it."""

    def __init__(self, pieces: _Pieces, start: float = 0.0, end: float | None = None, reverse: bool = False):
        self._pieces = pieces
        self._start = float(start)
        self._end = float(pieces.length if end is None else end)
        self._reverse = reverse

    @property
    def length(self) -> float:
        return self._end - self._start

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, 2), unit tangents (N, 2)) at arc lengths s (N,) from this curve's start."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        u = self._end - s if self._reverse else self._start + s
        pts, tan = self._pieces.at(u)
        return pts, (-tan if self._reverse else tan)

    def point(self, s: float) -> np.ndarray:
        return self.at(s)[0][0]

    def tangent(self, s: float) -> np.ndarray:
        return self.at(s)[1][0]

    def offset(self, s, lateral) -> np.ndarray:
        """Points at arc lengths s shifted `lateral` m to the right of the direction of travel."""
        pts, tan = self.at(s)
        return pts - left_normal(tan) * np.asarray(lateral, dtype=np.float64)[..., None]

    def reversed(self) -> Curve:
        return Curve(self._pieces, self._start, self._end, not self._reverse)

    def sub(self, s0: float, s1: float) -> Curve:
        """The part between arc lengths s0 < s1 of this curve (same direction)."""
        if self._reverse:
            return Curve(self._pieces, self._end - s1, self._end - s0, True)
        return Curve(self._pieces, self._start + s0, self._start + s1, False)

    def max_turn(self) -> float:
        """Total |heading change| along the curve (rad), sampled."""
        _, tan = self.at(np.linspace(0.0, self.length, 65))
        h = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
        return float(np.abs(np.diff(h)).sum())

    # --- constructors -------------------------------------------------------------------------------
    @staticmethod
    def line(p0, p1) -> Curve:
        p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
        d = p1 - p0
        return Curve(_build(p0, float(np.arctan2(d[1], d[0])), [(float(np.linalg.norm(d)), 0.0)]))

    @staticmethod
    def arc(p0, p1, bend: float) -> Curve:
        """Circular arc from p0 to p1 whose heading turns by `bend` rad in all (+ = bends to the left)."""
        p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
        if abs(bend) < 1e-9:
            return Curve.line(p0, p1)
        d = p1 - p0
        chord = float(np.linalg.norm(d))
        k = 2.0 * np.sin(bend / 2.0) / chord
        h0 = float(np.arctan2(d[1], d[0])) - bend / 2.0
        return Curve(_build(p0, h0, [(bend / k, k)]))

    @staticmethod
    def circle(centre, radius: float, a0: float, a1: float) -> Curve:
        """Counter-clockwise (a1 > a0) or clockwise (a1 < a0) part of a circle between polar angles a0, a1."""
        c = np.asarray(centre, dtype=np.float64)
        p0 = c + radius * np.array([np.cos(a0), np.sin(a0)])
        sign = 1.0 if a1 > a0 else -1.0
        return Curve(_build(p0, a0 + sign * np.pi / 2, [(radius * abs(a1 - a0), sign / radius)]))

    @staticmethod
    def chain(p0, h0: float, pieces: Sequence[tuple[float, float]]) -> Curve:
        """Pieces (length m, curvature 1/m, + left) one after the other from point p0, heading h0."""
        return Curve(_build(np.asarray(p0, dtype=np.float64), h0, pieces))

    @staticmethod
    def through(points, radius: float = 60.0) -> Curve:
        """Straight legs between the waypoints, each inner corner rounded by a circular arc of up to
        `radius` m (smaller where a leg is too short: a fillet uses at most half of a shared leg)."""
        pts = np.asarray(points, dtype=np.float64)
        if len(pts) == 2:
            return Curve.line(pts[0], pts[1])
        legs = np.diff(pts, axis=0)
        leg_len = np.linalg.norm(legs, axis=1)
        heads = np.arctan2(legs[:, 1], legs[:, 0])
        turns = np.array([wrap(heads[i + 1] - heads[i]) for i in range(len(legs) - 1)])
        half_tan = np.tan(np.abs(turns) / 2.0)
        tangent_len = np.zeros(len(turns))
        radii = np.zeros(len(turns))
        for i, (turn, ht) in enumerate(zip(turns, half_tan)):
            if abs(turn) < 1e-9:
                continue
            room_in = leg_len[i] * (1.0 if i == 0 else 0.5)
            room_out = leg_len[i + 1] * (1.0 if i + 1 == len(legs) - 1 else 0.5)
            radii[i] = min(radius, min(room_in, room_out) / ht)
            tangent_len[i] = radii[i] * ht
        pieces: list[tuple[float, float]] = []
        for i in range(len(legs)):
            straight = (
                leg_len[i]
                - (tangent_len[i - 1] if i > 0 else 0.0)
                - (tangent_len[i] if i < len(turns) else 0.0)
            )
            pieces.append((max(straight, 0.0), 0.0))
            if i < len(turns) and radii[i] > 0:
                pieces.append((radii[i] * abs(turns[i]), np.sign(turns[i]) / radii[i]))
        return Curve(_build(pts[0], float(heads[0]), pieces))


def keyhole(
    p0, heading: np.ndarray, width: float, radius: float, lead: float = 1.0, swing: float | None = None
):
    """A U-turn from p0 (unit `heading`) to p0 + width * left normal, heading reversed: straight `lead` m,
    a right arc, a left arc of `radius` m through more than 180 degrees, a right arc, straight `lead` m.
    Every piece has a radius >= min(radius, swing). Returns the Curve."""
    swing = radius if swing is None else swing
    cos_b = (width / 2.0 + swing) / (swing + radius)
    beta = float(np.arccos(np.clip(cos_b, -1.0, 1.0)))
    h0 = float(np.arctan2(heading[1], heading[0]))
    pieces = [
        (lead, 0.0),
        (swing * beta, -1.0 / swing),
        (radius * (np.pi + 2 * beta), 1.0 / radius),
        (swing * beta, -1.0 / swing),
        (lead, 0.0),
    ]
    return Curve.chain(p0, h0, pieces)


def segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) distance of points (N, 2) from the segment a-b."""
    d = b - a
    t = np.clip(((points - a) @ d) / max(float(d @ d), _EPS), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * d), axis=1)


def polyline_cumlength(line: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
