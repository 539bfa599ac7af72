"""Time one HiVT training step (forward + loss + backward + AdamW) on a realistic synthetic 32-scene batch.

The batch follows the HiVT batch contract (reference/hivt-hpnet-data.md §1.5, §3.1 recipe): per scene ~20 agents
(~30 % with a late start or an early end), 100 lane segments x 10 points (9 vectors) and lane-actor edges within
50 m, built directly as the batch dict (no map or CSV involved).

    python benchmarks/bench_hivt_step.py --threads 1 --steps 5            # hivt-64 and hivt-128
    python benchmarks/bench_hivt_step.py --models hivt-64 --save-batch /tmp/hivt_batch.pt
    python benchmarks/bench_hivt_step.py --retain-memory    # glibc malloc keeps freed memory (~10 % faster)
    python benchmarks/bench_hivt_step.py --models hivt-64 --steps 3 --compile   # eager beside torch.compile

Prints, per model, median and min wall seconds per step and median process CPU seconds per step.

To time the official ZikangZhou/HiVT on exactly the same input, load the saved dict in its environment and wrap it
as one already-batched TemporalData (its `forward`/`training_step` only read these fields):

    b = torch.load("/tmp/hivt_batch.pt")
    keys = ["x", "positions", "edge_index", "y", "padding_mask", "bos_mask", "rotate_angles", "lane_vectors",
            "is_intersections", "turn_directions", "traffic_controls", "lane_actor_index", "lane_actor_vectors",
            "av_index", "agent_index", "origin", "theta"]
    data = TemporalData(num_nodes=b["num_nodes"], **{k: b[k] for k in keys})
    data.batch, data.num_graphs = b["batch"], b["num_graphs"]
    data.bos_mask = data.bos_mask.t().contiguous().t()     # only for parallel=True on torch >= 2
    loss = model.training_step(data, 0)                    # note: official forward rotates data.y in place
"""

from __future__ import annotations

import argparse
import statistics
import time
from itertools import permutations

import numpy as np
import torch

HIST, FUT, STEPS = 20, 30, 50


def _scene(
    rng: np.random.Generator,
    num_agents: int,
    num_lanes: int,
    points_per_lane: int,
    radius: float,
    partial_fraction: float,
) -> dict:
    """One scene in the scene frame (AV at the origin heading +x at step 19)."""
    heading = rng.uniform(-np.pi, np.pi, num_agents)
    heading[0] = 0.0
    speed = rng.uniform(0.0, 15.0, num_agents)
    yaw_rate = rng.uniform(-0.2, 0.2, num_agents)
    start = rng.uniform(-40.0, 40.0, (num_agents, 2))
    start[0] = 0.0
    dt = (np.arange(STEPS) - (HIST - 1)) * 0.1  # time relative to step 19
    theta = heading[:, None] + yaw_rate[:, None] * dt
    pos = (
        start[:, None]
        + speed[:, None, None] * np.stack((np.cos(theta), np.sin(theta)), -1) * dt[None, :, None]
    )
    valid = np.ones((num_agents, STEPS), bool)
    for i in range(2, num_agents):  # rows 0 (AV) and 1 (AGENT) stay fully observed
        if rng.random() < partial_fraction:
            if rng.random() < 0.5:
                valid[i, : rng.integers(1, HIST - 2)] = False  # late start, still valid at step 19
            else:
                valid[i, rng.integers(10, STEPS - 1) :] = False  # early end (before or after step 19)
    padding = ~valid
    hist_valid = valid[:, :HIST]
    unpredictable = padding[:, HIST - 1] | (hist_valid.sum(1) < 2)
    padding[unpredictable, HIST:] = True
    positions = np.where(padding[..., None], 0.0, pos)
    angles = np.zeros(num_agents)
    for i in range(num_agents):
        steps = np.flatnonzero(hist_valid[i])
        if len(steps) > 1:
            d = positions[i, steps[-1]] - positions[i, steps[-2]]
            angles[i] = np.arctan2(d[1], d[0])
    bos = np.zeros((num_agents, HIST), bool)
    bos[:, 0] = ~padding[:, 0]
    bos[:, 1:] = padding[:, : HIST - 1] & ~padding[:, 1:HIST]
    x = np.zeros((num_agents, HIST, 2))
    both = ~(padding[:, : HIST - 1] | padding[:, 1:HIST])
    x[:, 1:] = np.where(both[..., None], positions[:, 1:HIST] - positions[:, : HIST - 1], 0.0)
    fut_ok = ~(padding[:, HIST - 1 : HIST] | padding[:, HIST:])
    y = np.where(fut_ok[..., None], positions[:, HIST:] - positions[:, HIST - 1 : HIST], 0.0)
    # lanes: random gently curved centerlines with ~2 m spacing
    lane_start = rng.uniform(-78.0, 78.0, (num_lanes, 2))
    lane_heading = rng.uniform(-np.pi, np.pi, num_lanes)[:, None] + np.linspace(0, 0.3, points_per_lane)
    step = rng.uniform(1.0, 3.0, (num_lanes, 1, 1))
    lines = lane_start[:, None] + np.cumsum(
        step * np.stack((np.cos(lane_heading), np.sin(lane_heading)), -1), 1
    )
    lane_pos = lines[:, :-1].reshape(-1, 2)
    lane_vec = (lines[:, 1:] - lines[:, :-1]).reshape(-1, 2)
    per_vector = points_per_lane - 1
    lane_attr = rng.integers(0, [2, 3, 2], (num_lanes, 3)).repeat(per_vector, 0)
    agents19 = np.flatnonzero(~padding[:, HIST - 1])
    rel = lane_pos[:, None] - positions[agents19, HIST - 1][None]  # [V, A19, 2]
    lane_idx, agent_col = np.nonzero(np.linalg.norm(rel, axis=-1) < radius)
    f32 = np.float32
    return {
        "x": x.astype(f32),
        "positions": positions.astype(f32),
        "y": y.astype(f32),
        "padding_mask": padding,
        "bos_mask": bos,
        "rotate_angles": angles.astype(f32),
        "lane_vectors": lane_vec.astype(f32),
        "is_intersections": lane_attr[:, 0].astype(np.uint8),
        "turn_directions": lane_attr[:, 1].astype(np.uint8),
        "traffic_controls": lane_attr[:, 2].astype(np.uint8),
        "lane_actor_index": np.stack((lane_idx, agents19[agent_col])),
        "lane_actor_vectors": rel[lane_idx, agent_col].astype(f32),
        "edge_index": np.array(list(permutations(range(num_agents), 2)), dtype=np.int64).reshape(-1, 2).T,
    }


def make_synthetic_batch(
    num_scenes: int = 32,
    agents_per_scene: int = 20,
    lanes_per_scene: int = 100,
    points_per_lane: int = 10,
    seed: int = 0,
    radius: float = 50.0,
    partial_fraction: float = 0.3,
) -> dict:
    """A HiVT-contract batch dict of `num_scenes` synthetic scenes (indices offset like PyG batching)."""
    rng = np.random.default_rng(seed)
    scenes = [
        _scene(rng, agents_per_scene, lanes_per_scene, points_per_lane, radius, partial_fraction)
        for _ in range(num_scenes)
    ]
    cat = {
        k: np.concatenate([s[k] for s in scenes])
        for k in scenes[0]
        if k not in ("edge_index", "lane_actor_index")
    }
    node_off = np.cumsum([0] + [len(s["x"]) for s in scenes])
    lane_off = np.cumsum([0] + [len(s["lane_vectors"]) for s in scenes])
    edge_index = np.concatenate([s["edge_index"] + node_off[b] for b, s in enumerate(scenes)], 1)
    lane_actor = np.concatenate(
        [s["lane_actor_index"] + np.array([[lane_off[b]], [node_off[b]]]) for b, s in enumerate(scenes)], 1
    )
    batch = {k: torch.from_numpy(v) for k, v in cat.items()}
    batch.update(
        edge_index=torch.from_numpy(edge_index),
        lane_actor_index=torch.from_numpy(lane_actor),
        av_index=torch.from_numpy(node_off[:-1].copy()),
        agent_index=torch.from_numpy(node_off[:-1] + 1),
        origin=torch.zeros(num_scenes, 2),
        theta=torch.zeros(num_scenes),
        batch=torch.from_numpy(np.repeat(np.arange(num_scenes), np.diff(node_off))),
        num_nodes=int(node_off[-1]),
        num_graphs=num_scenes,
        seq_id=[f"synthetic-{seed}-{b}" for b in range(num_scenes)],
        city=["SYN"] * num_scenes,
    )
    return batch


def time_training_steps(
    name: str, batch: dict, steps: int, seed: int = 0, compiled: bool = False
) -> dict[str, float]:
    """Median/min wall and median process-CPU seconds of `steps` training steps (after one warm-up step).

    `compiled`: the same model (same seed, so the same weights) through `torch.compile(dynamic=True)`; the
    warm-up step's wall time (`first_wall`) then includes compilation. `y_hat0` [F, N, 30, 2]: the first outputs.
    """
    from fltp_flower.models.hivt import HiVT, targets_in_agent_frame
    from fltp_flower.models.losses import hivt_loss
    from fltp_flower.models.optim import decay_groups

    torch.manual_seed(seed)
    model = HiVT.from_preset(name).train()
    optimizer = torch.optim.AdamW(decay_groups(model, 1e-4), lr=5e-4)
    forward = torch.compile(model, dynamic=True) if compiled else model
    y_agent = targets_in_agent_frame(batch)
    reg_mask = ~batch["padding_mask"][:, HIST:]
    walls, cpus, losses, first = [], [], [], None
    for _ in range(steps + 1):
        w0, c0 = time.perf_counter(), time.process_time()
        y_hat, pi = forward(batch)
        if first is None:
            first = y_hat.detach().clone()
        loss = hivt_loss(y_hat, pi, y_agent, reg_mask)[0]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
        losses.append(loss.item())
    first_wall, walls, cpus = walls[0], walls[1:], cpus[1:]
    return {
        "first_wall": first_wall,
        "y_hat0": first,
        "params": sum(p.numel() for p in model.parameters()),
        "wall_median": statistics.median(walls),
        "wall_min": min(walls),
        "cpu_median": statistics.median(cpus),
        "loss_first": losses[0],
        "loss_last": losses[-1],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["hivt-64", "hivt-128"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--scenes", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save-batch", default=None, help="torch.save the batch dict to this path")
    parser.add_argument("--retain-memory", action="store_true", help="glibc malloc tuning (ops.retain_freed_memory)")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile(dynamic=True), side by side")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.retain_memory:
        from fltp_flower.models.hivt.ops import retain_freed_memory

        print(f"retain_freed_memory: {retain_freed_memory()}")
    batch = make_synthetic_batch(args.scenes, seed=args.seed)
    if args.save_batch:
        torch.save(batch, args.save_batch)
    print(
        f"batch: {args.scenes} scenes, {batch['num_nodes']} agents, {batch['edge_index'].shape[1]} agent pairs, "
        f"{len(batch['lane_vectors'])} lane vectors, {batch['lane_actor_index'].shape[1]} lane-actor edges; "
        f"threads={args.threads}"
    )
    for name in args.models:
        r = time_training_steps(name, batch, args.steps, args.seed)
        print(
            f"{name}: {r['params']:,} params  wall/step median {r['wall_median']:.3f} s (min {r['wall_min']:.3f})"
            f"  CPU/step median {r['cpu_median']:.3f} s  loss {r['loss_first']:.3f} -> {r['loss_last']:.3f}"
        )
        if args.compile:
            c = time_training_steps(name, batch, args.steps, args.seed, compiled=True)
            print(
                f"{name} compiled: first step (with compilation) {c['first_wall']:.1f} s wall; "
                f"CPU/step median {c['cpu_median']:.3f} s ({r['cpu_median'] / c['cpu_median']:.2f}x eager); "
                f"first outputs max |dy| {(c['y_hat0'] - r['y_hat0']).abs().max().item():.2e}"
            )


if __name__ == "__main__":
    main()
