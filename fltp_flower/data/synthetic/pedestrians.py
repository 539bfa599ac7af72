"""Pedestrians: walkers on a graph of sidewalks and crosswalks, with random pauses.

Nodes are the ends of sidewalk segments and crosswalks (ends closer than `JOIN_M` are one node); a walker at
a node takes a random other edge (turns back at a dead end). It steps onto a crosswalk only when the traffic
allows (`step(dt, crossing_clear)`); vehicles then give way to it (traffic.py).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from fltp_flower.data.synthetic.network import RoadNetwork

JOIN_M = 3.0  # m: segment ends this close are the same node


class Pedestrians:
    """Q walkers. Edge e runs from node a[e] to node b[e]; a walker is on edge `edge` at `s` m from its start,
    going forwards (`sign` +1) or backwards (-1)."""

    def __init__(self, net: RoadNetwork, per_100m: float, rng: np.random.Generator, first_uid: int) -> None:
        segs = np.concatenate([net.sidewalks, net.crosswalks]).reshape(-1, 2, 2)
        self.crossing = np.concatenate([np.full(net.sidewalks.shape[0], -1), np.arange(net.crosswalks.shape[0])])
        self.n_crossings = int(net.crosswalks.shape[0])
        self.start, self.end = segs[:, 0], segs[:, 1]
        self.length = np.maximum(np.linalg.norm(self.end - self.start, axis=1), 1e-6)
        self.a, self.b, self.incident = self._graph(segs)
        walks = np.flatnonzero(self.crossing < 0)
        counts = rng.poisson(per_100m * self.length[walks] / 100.0) if walks.shape[0] else np.zeros(0, np.int64)
        self.edge = np.repeat(walks, counts).astype(np.int64)
        q = self.edge.shape[0]
        self.rng = rng
        self.s = rng.uniform(0, self.length[self.edge]) if q else np.zeros(0)
        self.sign = np.where(rng.random(q) < 0.5, 1.0, -1.0)
        self.speed = rng.uniform(0.9, 1.6, q)
        self.pause = np.zeros(q)
        self.uid = first_uid + np.arange(q, dtype=np.int64)
        self._before = (self.edge.copy(), self.s.copy(), self.sign.copy())
        self._heading = self._direction_angle()

    @property
    def count(self) -> int:
        return int(self.edge.shape[0])

    @staticmethod
    def _graph(segs: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[list[int]]]:
        """Node of each edge end (ends within JOIN_M joined, transitively) and the edges at each node."""
        ends = segs.reshape(-1, 2)
        if ends.shape[0] == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), []
        pairs = cKDTree(ends).query_pairs(JOIN_M, output_type="ndarray")
        links = coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=(ends.shape[0],) * 2)
        count, node = connected_components(links, directed=False)
        a, b = node[0::2], node[1::2]
        incident: list[list[int]] = [[] for _ in range(count)]
        for e in range(a.shape[0]):
            incident[a[e]].append(e)
            incident[b[e]].append(e)
        return a, b, incident

    def _direction_angle(self) -> np.ndarray:
        d = (self.end[self.edge] - self.start[self.edge]) * self.sign[:, None]
        return np.arctan2(d[:, 1], d[:, 0]) if self.count else np.zeros(0)

    def crossing_busy(self) -> np.ndarray:
        """(X,) bool: a walker is on the crosswalk."""
        busy = np.zeros(self.n_crossings, bool)
        on = self.crossing[self.edge]
        busy[on[on >= 0]] = True
        return busy

    def step(self, dt: float, crossing_clear: np.ndarray) -> None:
        """Advance every walker by `dt` s; walkers reaching a node pick their next edge."""
        self._before = (self.edge.copy(), self.s.copy(), self.sign.copy())
        q = self.count
        if q == 0:
            return
        moving = self.pause <= 0
        self.s = self.s + np.where(moving, self.sign * self.speed * dt, 0.0)
        for w in np.flatnonzero((self.s < 0) | (self.s > self.length[self.edge])):
            self._arrive(int(w), crossing_clear)
        start_pause = moving & (self.crossing[self.edge] < 0) & (self.rng.random(q) < 0.03 * dt)
        self.pause = np.where(start_pause, self.rng.uniform(2.0, 15.0, q), self.pause - dt)
        self._heading = self._direction_angle()

    def _arrive(self, w: int, crossing_clear: np.ndarray) -> None:
        e = int(self.edge[w])
        node = int(self.b[e] if self.sign[w] > 0 else self.a[e])
        options = [o for o in self.incident[node] if o != e] or [e]
        nxt = options[int(self.rng.integers(len(options)))]
        x = int(self.crossing[nxt])
        if nxt != e and x >= 0 and not crossing_clear[x]:  # wait at the kerb for a gap in the traffic
            self.s[w] = float(np.clip(self.s[w], 0.0, self.length[e]))
            return
        self.edge[w] = nxt
        forward = int(self.a[nxt]) == node if nxt != e else self.sign[w] < 0
        self.sign[w] = 1.0 if forward else -1.0
        self.s[w] = 0.0 if forward else float(self.length[nxt])

    def hold(self, walkers: np.ndarray) -> None:
        """Put `walkers` back where they were before the last step."""
        edge, s, sign = self._before
        self.edge[walkers], self.s[walkers], self.sign[walkers] = edge[walkers], s[walkers], sign[walkers]
        self._heading = self._direction_angle()

    def positions(self) -> np.ndarray:
        """(Q, 2) xy of every walker."""
        if self.count == 0:
            return np.zeros((0, 2))
        d = (self.end[self.edge] - self.start[self.edge]) / self.length[self.edge, None]
        return self.start[self.edge] + d * self.s[:, None]

    def heading(self) -> np.ndarray:
        """(Q,) walking direction (rad)."""
        return self._heading
