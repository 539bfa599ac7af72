"""HiVT model: official architecture (names, shapes, counts), invariances, masking, loss, optimiser groups."""

from __future__ import annotations

import math
from itertools import permutations

import pytest
import torch

from fltp_flower.models.hivt import (
    HiVT,
    export_official_state_dict,
    load_official_checkpoint,
    targets_in_agent_frame,
)
from fltp_flower.models.hivt import edge_mlp as edge_mlp_module
from fltp_flower.models.hivt.attention import edge_layout, graph_attention, padded_attention
from fltp_flower.models.hivt.embedding import MultipleInputEmbedding, SingleInputEmbedding
from fltp_flower.models.hivt.local_encoder import rotate_rows
from fltp_flower.models.hivt.official import OfficialCheckpointError
from fltp_flower.models.hivt.ops import dropout
from fltp_flower.models.losses import hivt_loss, soft_target_cross_entropy
from fltp_flower.models.optim import decay_groups, decay_names

H, F = 20, 30


def _scene(
    gen: torch.Generator,
    starts: list[tuple[float, float]],
    late: dict[int, int],
    end: dict[int, int],
    num_lanes: int = 4,
) -> dict:
    """One scene: agents moving in straight lines from `starts`, agent i missing before late[i] / after end[i]."""
    n = len(starts)
    heading = torch.rand(n, generator=gen) * 2 * math.pi
    speed = 1.0 + 9.0 * torch.rand(n, generator=gen)
    t = (torch.arange(50) - 19).float() * 0.1
    direction = torch.stack((heading.cos(), heading.sin()), -1)
    pos = torch.tensor(starts)[:, None] + speed[:, None, None] * direction[:, None] * t[None, :, None]
    valid = torch.ones(n, 50, dtype=torch.bool)
    for i, s in late.items():
        valid[i, :s] = False
    for i, e in end.items():
        valid[i, e:] = False
    pad = ~valid
    pad[pad[:, 19] | (valid[:, :20].sum(1) < 2), 20:] = True
    positions = torch.where(pad[..., None], 0.0, pos)
    angles = torch.zeros(n)
    for i in range(n):
        steps = torch.nonzero(valid[i, :20]).flatten()
        if len(steps) > 1:
            d = positions[i, steps[-1]] - positions[i, steps[-2]]
            angles[i] = torch.atan2(d[1], d[0])
    bos = torch.zeros(n, 20, dtype=torch.bool)
    bos[:, 0] = ~pad[:, 0]
    bos[:, 1:] = pad[:, :19] & ~pad[:, 1:20]
    x = torch.zeros(n, 20, 2)
    both = ~(pad[:, :19] | pad[:, 1:20])
    x[:, 1:] = torch.where(both[..., None], positions[:, 1:20] - positions[:, :19], 0.0)
    fut = ~(pad[:, 19:20] | pad[:, 20:])
    y = torch.where(fut[..., None], positions[:, 20:] - positions[:, 19:20], 0.0)
    lane_start = (torch.rand(num_lanes, 2, generator=gen) - 0.5) * 60
    lane_dir = torch.rand(num_lanes, 1, generator=gen) * 2 * math.pi
    pts = (
        lane_start[:, None]
        + torch.arange(5.0)[None, :, None] * 3 * torch.cat((lane_dir.cos(), lane_dir.sin()), -1)[:, None]
    )
    lane_pos = pts[:, :-1].reshape(-1, 2)
    lane_vec = (pts[:, 1:] - pts[:, :-1]).reshape(-1, 2)
    attrs = torch.stack(
        [torch.randint(0, k, (num_lanes,), generator=gen) for k in (2, 3, 2)], -1
    ).repeat_interleave(4, 0)
    agents19 = torch.nonzero(~pad[:, 19]).flatten()
    rel = lane_pos[:, None] - positions[agents19, 19][None]
    lane_idx, col = torch.nonzero(rel.norm(dim=-1) < 45.0, as_tuple=True)
    return {
        "x": x,
        "positions": positions,
        "y": y,
        "padding_mask": pad,
        "bos_mask": bos,
        "rotate_angles": angles,
        "lane_vectors": lane_vec,
        "is_intersections": attrs[:, 0].to(torch.uint8),
        "turn_directions": attrs[:, 1].to(torch.uint8),
        "traffic_controls": attrs[:, 2].to(torch.uint8),
        "lane_actor_index": torch.stack((lane_idx, agents19[col])),
        "lane_actor_vectors": rel[lane_idx, col],
        "edge_index": torch.tensor(list(permutations(range(n), 2))).t(),
    }


def _collate(scenes: list[dict]) -> dict:
    batch = {
        k: torch.cat([s[k] for s in scenes]) for k in scenes[0] if k not in ("edge_index", "lane_actor_index")
    }
    n = [len(s["x"]) for s in scenes]
    nl = [len(s["lane_vectors"]) for s in scenes]
    off, loff = [sum(n[:b]) for b in range(len(n))], [sum(nl[:b]) for b in range(len(n))]
    batch["edge_index"] = torch.cat([s["edge_index"] + off[b] for b, s in enumerate(scenes)], 1)
    batch["lane_actor_index"] = torch.cat(
        [s["lane_actor_index"] + torch.tensor([[loff[b]], [off[b]]]) for b, s in enumerate(scenes)], 1
    )
    batch.update(
        av_index=torch.tensor(off),
        agent_index=torch.tensor(off) + 1,
        origin=torch.zeros(len(n), 2),
        theta=torch.zeros(len(n)),
        batch=torch.repeat_interleave(torch.arange(len(n)), torch.tensor(n)),
        num_nodes=sum(n),
        num_graphs=len(n),
        seq_id=[str(b) for b in range(len(n))],
        city=["X"] * len(n),
    )
    return batch


def tiny_batch(seed: int = 0) -> dict:
    """3 scenes, 4-5 agents each; agent 3 of scene 0 starts late, agent 2 of scene 1 ends at step 12,
    agent 4 of scene 2 ends at step 30; scene 2's agent 3 is > 100 m from everyone."""
    gen = torch.Generator().manual_seed(seed)
    return _collate(
        [
            _scene(gen, [(0, 0), (8, 3), (-10, 5), (4, -12)], late={3: 7}, end={}),
            _scene(gen, [(0, 0), (5, 5), (-6, 2), (15, -4), (3, 9)], late={}, end={2: 12}),
            _scene(gen, [(0, 0), (-7, -3), (6, 10), (300, 300), (-4, 6)], late={4: 3}, end={4: 30}),
        ]
    )


@pytest.fixture(scope="module")
def model64() -> HiVT:
    torch.manual_seed(0)
    return HiVT.from_preset("hivt-64").eval()


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize(
    "name,total,parts",
    [
        ("hivt-64", 653_369, (365_056, 250_816, 37_497)),
        ("hivt-128", 2_559_993, (1_434_624, 993_152, 132_217)),
    ],
)
def test_parameter_counts_match_official(name: str, total: int, parts: tuple[int, int, int]) -> None:
    model = HiVT.from_preset(name)
    assert count(model) == total
    assert (count(model.local_encoder), count(model.global_interactor), count(model.decoder)) == parts


def test_state_dict_names_and_shapes_match_official(model64: HiVT) -> None:
    sd = model64.state_dict()
    official = {  # read from ZikangZhou/HiVT models/*.py (state_dict of HiVT(embed_dim=64))
        "local_encoder.aa_encoder.bos_token": (20, 64),
        "local_encoder.aa_encoder.center_embed.embed.0.weight": (64, 2),
        "local_encoder.aa_encoder.center_embed.embed.7.bias": (64,),
        "local_encoder.aa_encoder.nbr_embed.module_list.1.3.weight": (64, 64),
        "local_encoder.aa_encoder.nbr_embed.aggr_embed.2.weight": (64, 64),
        "local_encoder.aa_encoder.mlp.3.weight": (64, 256),
        "local_encoder.temporal_encoder.padding_token": (20, 1, 64),
        "local_encoder.temporal_encoder.cls_token": (1, 1, 64),
        "local_encoder.temporal_encoder.pos_embed": (21, 1, 64),
        "local_encoder.temporal_encoder.transformer_encoder.layers.3.self_attn.in_proj_weight": (192, 64),
        "local_encoder.temporal_encoder.transformer_encoder.layers.0.self_attn.out_proj.weight": (64, 64),
        "local_encoder.temporal_encoder.transformer_encoder.layers.2.linear1.weight": (256, 64),
        "local_encoder.temporal_encoder.transformer_encoder.norm.weight": (64,),
        "local_encoder.al_encoder.lane_embed.module_list.0.0.weight": (64, 2),
        "local_encoder.al_encoder.is_intersection_embed": (2, 64),
        "local_encoder.al_encoder.turn_direction_embed": (3, 64),
        "local_encoder.al_encoder.traffic_control_embed": (2, 64),
        "local_encoder.al_encoder.lin_ih.weight": (64, 64),
        "global_interactor.rel_embed.module_list.1.0.weight": (64, 2),
        "global_interactor.global_interactor_layers.2.lin_k_edge.weight": (64, 64),
        "global_interactor.global_interactor_layers.0.lin_q_node.bias": (64,),
        "global_interactor.multihead_proj.weight": (384, 64),
        "decoder.aggr_embed.0.weight": (64, 128),
        "decoder.loc.3.weight": (60, 64),
        "decoder.scale.3.bias": (60,),
        "decoder.pi.6.weight": (1, 64),
    }
    for key, shape in official.items():
        assert tuple(sd[key].shape) == shape, key
    assert len(sd) == 275  # + the official's attn_mask buffer = its 276 state_dict entries
    assert not any("attn_mask" in k for k in sd)


def test_forward_shapes_positive_scale_and_batch_untouched(model64: HiVT) -> None:
    batch = tiny_batch()
    before = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    with torch.no_grad():
        y_hat, pi = model64(batch)
    n = batch["num_nodes"]
    assert y_hat.shape == (6, n, F, 4) and pi.shape == (n, 6)
    assert torch.isfinite(y_hat).all() and torch.isfinite(pi).all()
    assert (y_hat[..., 2:] >= 1e-3).all()
    for k, v in before.items():
        assert torch.equal(batch[k], v), f"forward mutated batch[{k!r}]"


def _rotate(v: torch.Tensor, phi: float) -> torch.Tensor:
    """Rotate row vectors counter-clockwise by phi."""
    c, s = math.cos(phi), math.sin(phi)
    return v @ torch.tensor([[c, s], [-s, c]])


def test_rotation_translation_invariance(model64: HiVT) -> None:
    batch = tiny_batch(1)
    phi, shift = 0.7, torch.tensor([25.0, -40.0])
    moved = dict(batch)
    valid = ~batch["padding_mask"]
    moved["positions"] = torch.where(valid[..., None], _rotate(batch["positions"], phi) + shift, 0.0)
    for key in ("x", "y", "lane_vectors", "lane_actor_vectors"):
        moved[key] = _rotate(batch[key], phi)
    moved["rotate_angles"] = batch["rotate_angles"] + phi
    with torch.no_grad():
        y1, p1 = model64(batch)
        y2, p2 = model64(moved)
    torch.testing.assert_close(y2, y1, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(p2, p1, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(
        targets_in_agent_frame(moved), targets_in_agent_frame(batch), atol=1e-4, rtol=1e-4
    )


def test_padded_steps_do_not_matter(model64: HiVT) -> None:
    batch = tiny_batch(2)
    changed = dict(batch)
    changed["positions"] = torch.where(
        batch["padding_mask"][..., None], torch.full_like(batch["positions"], 7.5), batch["positions"]
    )
    assert not torch.equal(changed["positions"], batch["positions"])
    with torch.no_grad():
        y1, p1 = model64(batch)
        y2, p2 = model64(changed)
    assert torch.equal(y1, y2) and torch.equal(p1, p2)


def test_far_agent_receives_no_agent_messages(model64: HiVT) -> None:
    batch = tiny_batch(3)
    isolated = 9 + 3  # scene 2 starts at row 9; its agent 3 is at (300, 300)
    near = 9 + 1
    perturbed = dict(batch)
    others = torch.ones(batch["num_nodes"], dtype=torch.bool)
    others[isolated] = False
    gen = torch.Generator().manual_seed(5)
    noise = torch.randn(batch["x"].shape, generator=gen)
    perturbed["x"] = torch.where(
        others[:, None, None] & ~batch["padding_mask"][:, :20, None], batch["x"] + noise, batch["x"]
    )
    cos, sin = batch["rotate_angles"].cos(), batch["rotate_angles"].sin()
    with torch.no_grad():
        a = model64.local_encoder(batch, cos, sin)
        b = model64.local_encoder(perturbed, cos, sin)
    torch.testing.assert_close(a[isolated], b[isolated], atol=0, rtol=0)
    assert (a[near] - b[near]).abs().max() > 1e-4  # a connected agent does see the change


def test_loss_decreases_with_adamw() -> None:
    torch.manual_seed(0)
    model = HiVT.from_preset("hivt-64", dropout=0.0).train()
    batch = tiny_batch(4)
    opt = torch.optim.AdamW(decay_groups(model, 1e-4), lr=5e-4)
    y, mask = targets_in_agent_frame(batch), ~batch["padding_mask"][:, 20:]
    losses = []
    for _ in range(20):
        loss = hivt_loss(*model(batch), y, mask)[0]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(p.grad is not None for p in model.parameters())
    assert losses[-1] < losses[0] - 0.5, losses


def test_loss_best_mode_and_soft_target_by_hand() -> None:
    # one agent, 2 modes, 2 future steps (2nd step unobserved); mode 1 is closer to y
    y = torch.tensor([[[1.0, 0.0], [9.0, 9.0]]])
    mask = torch.tensor([[True, False]])
    loc = torch.tensor([[[[3.0, 0.0], [0.0, 0.0]]], [[[1.0, 1.0], [50.0, 50.0]]]])  # [F=2, N=1, H=2, 2]
    scale = torch.full_like(loc, 2.0)
    y_hat = torch.cat((loc, scale), -1)
    pi = torch.tensor([[0.0, math.log(3.0)]])
    loss, reg, cls = hivt_loss(y_hat, pi, y, mask)
    # reg: mode 1 at step 0: (log 4 + 0/2) + (log 4 + 1/2) over 2 coordinates
    assert reg.item() == pytest.approx((2 * math.log(4.0) + 0.5) / 2)
    target = torch.softmax(torch.tensor([-2.0, -1.0]), 0)  # -l2 / valid_steps: l2 = (2, 1), 1 valid step
    log_p = torch.log(torch.tensor([0.25, 0.75]))
    assert cls.item() == pytest.approx(float(-(target * log_p).sum()), rel=1e-6)
    assert loss.item() == pytest.approx(reg.item() + cls.item())
    assert soft_target_cross_entropy(pi, torch.tensor([[0.0, 1.0]])).item() == pytest.approx(-math.log(0.75))


def test_loss_without_valid_future_is_zero() -> None:
    y_hat = torch.randn(6, 2, F, 4, requires_grad=True)
    loss, _, _ = hivt_loss(
        y_hat, torch.randn(2, 6), torch.zeros(2, F, 2), torch.zeros(2, F, dtype=torch.bool)
    )
    assert loss.item() == 0.0


def test_decay_groups_follow_official_rule(model64: HiVT) -> None:
    decay, no_decay = decay_names(model64)
    assert set(decay).isdisjoint(no_decay) and len(decay) + len(no_decay) == len(list(model64.parameters()))
    assert "local_encoder.aa_encoder.lin_q.weight" in decay
    assert "local_encoder.temporal_encoder.transformer_encoder.layers.0.self_attn.in_proj_weight" in decay
    assert "local_encoder.temporal_encoder.transformer_encoder.layers.0.self_attn.out_proj.weight" in decay
    for name in (
        "local_encoder.aa_encoder.lin_q.bias",
        "local_encoder.aa_encoder.norm1.weight",
        "local_encoder.aa_encoder.bos_token",
        "local_encoder.temporal_encoder.cls_token",
        "local_encoder.al_encoder.turn_direction_embed",
        "local_encoder.temporal_encoder.transformer_encoder.layers.0.self_attn.in_proj_bias",
    ):
        assert name in no_decay
    assert all(n.endswith("weight") for n in decay)
    groups = decay_groups(model64, 1e-4)
    assert [g["weight_decay"] for g in groups] == [1e-4, 0.0]
    assert sum(len(g["params"]) for g in groups) == len(list(model64.parameters()))


def _aa_per_step_reference(enc, batch: dict, radius: float = 50.0) -> torch.Tensor:
    """The official parallel=False loop: one graph per step, compact edges, segment softmax, module-by-module."""
    pos, x, pad = batch["positions"], batch["x"], batch["padding_mask"]
    cos, sin = batch["rotate_angles"].cos(), batch["rotate_angles"].sin()
    src, dst = batch["edge_index"]
    outs = []
    for t in range(20):
        keep = ~pad[src, t] & ~pad[dst, t]
        s, d = src[keep], dst[keep]
        rel = pos[s, t] - pos[d, t]
        near = torch.norm(rel, dim=-1) < radius
        s, d, rel = s[near], d[near], rel[near]
        center = enc.center_embed.embed(rotate_rows(x[:, t], cos, sin))
        center = torch.where(batch["bos_mask"][:, t : t + 1], enc.bos_token[t], center)
        h = enc.norm1(center)
        nbr = enc.nbr_embed.reference_forward(
            [rotate_rows(x[s, t], cos[d], sin[d]), rotate_rows(rel, cos[d], sin[d])]
        )
        agg = graph_attention(enc.lin_q(h), enc.lin_k(nbr), enc.lin_v(nbr), d, enc.num_heads, 0.0, False)
        gate = torch.sigmoid(enc.lin_ih(agg) + enc.lin_hh(h))
        center = center + enc.out_proj(agg + gate * (enc.lin_self(h) - agg))
        outs.append(center + enc.mlp(enc.norm2(center)))
    return torch.stack(outs)


def test_batched_aa_encoder_equals_per_step_loop(model64: HiVT) -> None:
    batch = tiny_batch(5)
    enc = model64.local_encoder.aa_encoder
    cos, sin = batch["rotate_angles"].cos(), batch["rotate_angles"].sin()
    with torch.no_grad():
        fast = enc(
            batch["x"],
            batch["positions"][:, :20],
            ~batch["padding_mask"][:, :20],
            batch["bos_mask"],
            batch["edge_index"],
            cos,
            sin,
            50.0,
        )
        ref = _aa_per_step_reference(enc, batch)
    torch.testing.assert_close(fast, ref, atol=2e-5, rtol=1e-4)


def test_fast_embeddings_equal_module_by_module() -> None:
    torch.manual_seed(1)
    multi, single = MultipleInputEmbedding([2, 2], 16), SingleInputEmbedding(2, 16)
    for p in list(multi.parameters()) + list(single.parameters()):  # non-trivial LayerNorm affine too
        p.data.add_(0.1 * torch.randn_like(p))
    u, w = 20 * torch.randn(50, 2), 20 * torch.randn(50, 2)
    table = torch.randn(12, 16)
    codes = torch.randint(0, 12, (50,))
    torch.testing.assert_close(
        multi([u, w], codes, table), multi.reference_forward([u, w], [table[codes]]), atol=1e-5, rtol=1e-4
    )
    torch.testing.assert_close(multi([u, w]), multi.reference_forward([u, w]), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(single(u), single.embed(u), atol=1e-5, rtol=1e-4)


def test_chunked_embedding_gradients_equal_autograd_reference(monkeypatch) -> None:
    """The row-chunked MLP (several chunks, scattered into padded rows) has the module-by-module gradients."""
    monkeypatch.setattr(edge_mlp_module, "CHUNK_ROWS", 7)
    torch.manual_seed(3)
    multi = MultipleInputEmbedding([2, 2], 16).double()
    for p in multi.parameters():
        p.data.add_(0.1 * torch.randn_like(p))
    u, w = 20 * torch.randn(30, 2, dtype=torch.double), 20 * torch.randn(30, 2, dtype=torch.double)
    table = torch.randn(12, 16, dtype=torch.double, requires_grad=True)
    codes = torch.randint(0, 12, (30,))
    rows = torch.randperm(41)[:30]  # 11 filler rows
    weights = torch.randn(30, 16, dtype=torch.double)
    params = [*multi.parameters(), table]
    fast = multi([u, w], codes, table, out_rows=(rows, 41))
    assert fast.shape == (41, 16) and torch.isfinite(fast).all()
    fast_grads = torch.autograd.grad((fast[rows] * weights).sum(), params)
    ref = multi.reference_forward([u, w], [table[codes]])
    ref_grads = torch.autograd.grad((ref * weights).sum(), params)
    torch.testing.assert_close(fast[rows], ref)
    for got, want in zip(fast_grads, ref_grads):
        torch.testing.assert_close(got, want)


def test_padded_attention_equals_segment_softmax_attention() -> None:
    torch.manual_seed(2)
    num_targets, dim, heads = 7, 16, 4
    index = torch.tensor([0, 3, 3, 1, 0, 3, 6, 6, 6, 6, 3, 0])  # targets 2, 4, 5 receive nothing
    lin_k, lin_v = torch.nn.Linear(dim, dim), torch.nn.Linear(dim, dim)
    query, messages = torch.randn(num_targets, dim), torch.randn(len(index), dim)
    layout = edge_layout(index, num_targets, max_buckets=2)
    fast = padded_attention(query, messages[layout.order], layout, lin_k, lin_v, heads, 0.0, False)
    ref = graph_attention(query, lin_k(messages), lin_v(messages), index, heads, 0.0, False)
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-4)
    assert torch.equal(fast[[2, 4, 5]], torch.zeros(3, dim))


def test_fast_dropout_statistics_and_seed() -> None:
    x = torch.ones(200_000)
    torch.manual_seed(3)
    a = dropout(x, 0.1, True)
    torch.manual_seed(3)
    b = dropout(x, 0.1, True)
    assert torch.equal(a, b)
    assert (a == 0).float().mean().item() == pytest.approx(0.1, abs=0.005)
    assert a.mean().item() == pytest.approx(1.0, abs=0.01)
    assert torch.equal(dropout(x, 0.1, False), x)


def test_official_checkpoint_round_trip(tmp_path, model64: HiVT) -> None:
    hparams = {
        "historical_steps": 20,
        "future_steps": 30,
        "num_modes": 6,
        "rotate": True,
        "node_dim": 2,
        "edge_dim": 2,
        "embed_dim": 64,
        "num_heads": 8,
        "dropout": 0.1,
        "num_temporal_layers": 4,
        "num_global_layers": 3,
        "local_radius": 50,
        "parallel": False,
        "lr": 5e-4,
        "weight_decay": 1e-4,
        "T_max": 64,
    }
    path = tmp_path / "epoch=63-step=411903.ckpt"
    torch.save(
        {"epoch": 63, "state_dict": export_official_state_dict(model64), "hyper_parameters": hparams}, path
    )
    loaded = load_official_checkpoint(path).eval()
    assert loaded.config.embed_dim == 64
    batch = tiny_batch(6)
    with torch.no_grad():
        for a, b in zip(model64(batch), loaded(batch)):
            assert torch.equal(a, b)
    bad = tmp_path / "bad.ckpt"
    torch.save(
        {
            "state_dict": export_official_state_dict(model64),
            "hyper_parameters": {**hparams, "embed_dim": 128},
        },
        bad,
    )
    with pytest.raises(OfficialCheckpointError, match="shape"):
        load_official_checkpoint(bad)
    state = export_official_state_dict(model64)
    del state["decoder.pi.6.weight"]
    torch.save({"state_dict": state, "hyper_parameters": hparams}, bad)
    with pytest.raises(OfficialCheckpointError, match="decoder.pi.6.weight"):
        load_official_checkpoint(bad)
