"""Seconds per HPNet training step (forward + loss + backward + AdamW) on synthetic scenes.

Scenes: ~20 agents (30 % with a late start or early end) driving along a grid of 10 roads x 10 lane
segments of 10 m (100 lanes, 9 centerline vectors each, predecessor/successor chains, left neighbours).
Usage: python benchmarks/bench_hpnet_step.py [--threads 1] [--batches 2 8] [--presets hpnet hpnet-small]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from fltp_flower.data.scene import LaneMap, Scene
from fltp_flower.models.hpnet.features import collate_hpnet, hpnet_sample
from fltp_flower.models.hpnet.loss import hpnet_loss
from fltp_flower.models.hpnet.model import HPNet


def synthetic_scene(seed: int, num_agents: int = 20, roads: int = 10, segments: int = 10) -> Scene:
    """A grid of straight one-way roads along x, with agents moving on them (city-like offsets)."""
    rng = np.random.default_rng(seed)
    offset = np.array([2500.0, 1200.0])
    lines, succ, left = [], [], []
    for r in range(roads):
        for s in range(segments):
            x = np.linspace(-50 + 10 * s, -40 + 10 * s, 10)
            lines.append(np.stack([x, np.full(10, 4.0 * r) + 0.05 * np.sin(x)], -1) + offset)
            lane_id = 1000 + r * segments + s
            succ.append((lane_id + 1,) if s < segments - 1 else ())
            left.append(lane_id + segments if r < roads - 1 else -1)
    ids = np.arange(1000, 1000 + roads * segments)
    preds = tuple(((i - 1,) if (i - 1000) % segments else ()) for i in ids)
    lanes = LaneMap(ids, tuple(lines), rng.random(len(ids)) < 0.2, rng.integers(0, 3, len(ids)).astype(np.int8),
                    rng.random(len(ids)) < 0.1, np.array(left), np.full(len(ids), -1), preds, tuple(succ))
    t = np.arange(50) * 0.1
    x0 = rng.uniform(-50, 0, num_agents)
    speed = rng.uniform(2, 12, num_agents)
    lane_y = 4.0 * rng.integers(0, roads, num_agents)
    pos = np.stack([x0[:, None] + speed[:, None] * t, lane_y[:, None] + 0.3 * np.sin(t + x0[:, None])], -1) + offset
    valid = np.ones((num_agents, 50), bool)
    partial = rng.random(num_agents) < 0.3
    partial[0] = False
    for i in np.flatnonzero(partial):
        if rng.random() < 0.5:
            valid[i, : rng.integers(1, 15)] = False
        else:
            valid[i, rng.integers(25, 50):] = False
    pos = np.where(valid[..., None], pos, 0.0)
    return Scene(str(seed), "PIT", t, np.array([f"t{i}" for i in range(num_agents)]),
                 np.array(["AGENT", "AV"] + ["OTHERS"] * (num_agents - 2)), pos, valid, 0, 1, lanes, "synthetic")


def time_steps(model: HPNet, batch: dict, steps: int) -> tuple[float, float]:
    """Median (wall s, process CPU s) per training step after one warm-up step."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=1e-4)
    walls, cpus = [], []
    for i in range(steps + 1):
        w0, c0 = time.perf_counter(), time.process_time()
        loss, _ = hpnet_loss(model(batch), batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if i > 0:
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batches", type=int, nargs="+", default=[2, 8])
    parser.add_argument("--presets", nargs="+", default=["hpnet", "hpnet-small"])
    parser.add_argument("--steps", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"threads={args.threads} load_avg={os.getloadavg()[0]:.1f} torch={torch.__version__}")
    for preset in args.presets:
        model = HPNet.from_preset(preset).train()
        params = sum(p.numel() for p in model.parameters())
        for size in args.batches:
            batch = collate_hpnet([hpnet_sample(synthetic_scene(seed)) for seed in range(size)])
            wall, cpu = time_steps(model, batch, args.steps)
            print(f"{preset:12s} params={params:,} batch={size} agents={batch['agent_position'].shape[0]} "
                  f"lanes={batch['lane_length'].shape[0]}: {wall:.2f} s/step wall ({wall / size:.2f} s/scene), "
                  f"{cpu:.2f} CPU-s/step", flush=True)


if __name__ == "__main__":
    main()
