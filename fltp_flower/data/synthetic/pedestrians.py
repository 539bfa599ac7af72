"""Pedestrians for the traffic simulation: walkers going back and forth along straight sidewalks."""

from __future__ import annotations

import numpy as np

from fltp_flower.data.synthetic.network import RoadNetwork


class Pedestrians:
    """Q pedestrians walking back and forth along straight sidewalks, with random pauses."""

    def __init__(self, net: RoadNetwork, per_100m: float, rng: np.random.Generator, first_uid: int) -> None:
        walks = net.sidewalks
        lengths = np.linalg.norm(walks[:, 1] - walks[:, 0], axis=1) if walks.shape[0] else np.zeros(0)
        counts = rng.poisson(per_100m * lengths / 100.0)
        self.walk = np.repeat(np.arange(walks.shape[0]), counts)
        q = self.walk.shape[0]
        self.rng, self.start = rng, walks[self.walk, 0] if q else np.zeros((0, 2))
        self.length = lengths[self.walk]
        self.direction = (
            (walks[self.walk, 1] - walks[self.walk, 0]) / np.maximum(self.length, 1e-9)[:, None]
            if q
            else np.zeros((0, 2))
        )
        self.s = rng.uniform(0, self.length)
        self.sign = np.where(rng.random(q) < 0.5, 1.0, -1.0)
        self.speed = rng.uniform(0.9, 1.6, q)
        self.pause = np.zeros(q)
        self.uid = first_uid + np.arange(q, dtype=np.int64)

    def step(self, dt: float) -> None:
        """Advance every walker by `dt` seconds."""
        q = self.s.shape[0]
        moving = self.pause <= 0
        self.s = self.s + np.where(moving, self.sign * self.speed * dt, 0.0)
        turn = (self.s < 0) | (self.s > self.length)
        self.sign = np.where(turn, -self.sign, self.sign)
        self.s = np.clip(self.s, 0, self.length)
        start_pause = moving & (self.rng.random(q) < 0.03 * dt)
        self.pause = np.where(start_pause, self.rng.uniform(2.0, 15.0, q), self.pause - dt)

    def positions(self) -> np.ndarray:
        return self.start + self.direction * self.s[:, None]
