"""HPNet: parameter counts, shapes, loss, invariance, masking, lane k-hop edges, features and collate."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fltp_flower.data.errors import DataError
from fltp_flower.data.scene import LaneMap, Scene
from fltp_flower.models.hpnet.features import augment, collate_hpnet, hpnet_sample, target_future
from fltp_flower.models.hpnet.geometry import STABLE_ANGLE_CUT_EPS
from fltp_flower.models.hpnet.loss import hpnet_loss, predict_mask
from fltp_flower.models.hpnet.map_encoder import reachable_edges
from fltp_flower.models.hpnet.model import HPNet, hpnet_official, hpnet_small

torch.set_num_threads(1)


def _lanes(centerlines: list[np.ndarray], successors: list[tuple[int, ...]], left: list[int] | None = None) -> LaneMap:
    n = len(centerlines)
    ids = np.arange(100, 100 + n, dtype=np.int64)
    preds = [tuple(int(ids[j]) for j in range(n) if int(ids[i]) in successors[j]) for i in range(n)]
    return LaneMap(
        lane_ids=ids,
        centerlines=tuple(centerlines),
        is_intersection=np.arange(n) % 2 == 0,
        turn_direction=(np.arange(n) % 3).astype(np.int8),
        has_traffic_control=np.zeros(n, bool),
        left_neighbor=np.array(left if left is not None else [-1] * n, dtype=np.int64),
        right_neighbor=np.full(n, -1, dtype=np.int64),
        predecessors=tuple(preds),
        successors=tuple(successors),
    )


def _scene(seed: int = 0, num_agents: int = 4, num_lanes: int = 4, offset=(1000.0, 2000.0)) -> Scene:
    """Agents on gentle arcs (always moving), a gap and a late start; a chain of straight lanes."""
    rng = np.random.default_rng(seed)
    t = np.arange(50) * 0.1
    pos = np.zeros((num_agents, 50, 2))
    for i in range(num_agents):
        start, speed = rng.uniform(-15, 15, 2), rng.uniform(3, 9)
        angle = rng.uniform(-math.pi, math.pi) + rng.uniform(-0.3, 0.3) * t
        pos[i] = start + np.cumsum(speed * 0.1 * np.stack([np.cos(angle), np.sin(angle)], -1), axis=0)
    valid = np.ones((num_agents, 50), bool)
    valid[2, :4] = False  # late start
    valid[1, 8:11] = False  # gap in the history
    valid[3, 37:] = False  # leaves early
    pos = np.where(valid[..., None], pos + np.asarray(offset), 0.0)
    lines = [np.stack([np.linspace(-30 + 12 * j, -18 + 12 * j, 7), np.full(7, 2.0 * j)], -1) + offset
             for j in range(num_lanes)]
    succ = [((100 + j + 1,) if j < num_lanes - 1 else ()) for j in range(num_lanes)]
    return Scene(
        seq_id=str(seed), city="PIT", timestamps=t, track_ids=np.array([f"t{i}" for i in range(num_agents)]),
        object_types=np.array(["AGENT", "AV"] + ["OTHERS"] * (num_agents - 2)), positions=pos, valid=valid,
        agent_index=0, av_index=1, lanes=_lanes(lines, succ), source="test.csv",
    )


def _transform_scene(scene: Scene, angle: float, shift: np.ndarray) -> Scene:
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    pos = np.where(scene.valid[..., None], scene.positions @ rot.T + shift, 0.0)
    lanes = scene.lanes
    lanes = LaneMap(**{**lanes.__dict__, "centerlines": tuple(c @ rot.T + shift for c in lanes.centerlines)})
    return Scene(**{**scene.__dict__, "positions": pos, "lanes": lanes})


def _batch(*scenes: Scene) -> dict:
    return collate_hpnet([hpnet_sample(s) for s in scenes])


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_official_parameter_counts_and_names() -> None:
    official = HPNet(hpnet_official(laplace_scale=False))
    assert _count(official) == 4_069_881
    assert _count(official.Backbone) == 3_570_041
    assert _count(official.MapEncoder) == 499_840
    extended = HPNet(hpnet_official())
    assert _count(extended) - 4_069_881 == (128 * 128 + 128) + 2 * 128 + (128 * 60 + 60)
    names = dict(official.named_parameters())
    for name in ("Backbone.mode_tokens.weight", "Backbone.n2n_s_attn_layers.1.edge_k.weight",
                 "Backbone.t2m_attn_layer.mha_prenorm_dst.weight", "MapEncoder.l2l_emb_layer.mlp.0.weight",
                 "Backbone.prob_decoder.mlp.3.bias"):
        assert name in names
    assert "Backbone.m2m_s_attn_layers.0.edge_k.weight" not in names  # proposal mode attention: no edge attr
    assert names["MapEncoder.l2l_emb_layer.mlp.0.weight"].shape == (128, 7)


@pytest.mark.parametrize("config", [hpnet_small(), hpnet_official(hidden_dim=32, num_heads=4)])
def test_output_shapes_and_ranges(config) -> None:
    batch = _batch(_scene(0), _scene(1, num_agents=5, num_lanes=3))
    model = HPNet(config).eval()
    out = model(batch)
    n, h = batch["agent_position"].shape[0], config.num_historical_steps
    assert out["traj_propose"].shape == out["traj_refine"].shape == out["scale"].shape == (n, h, 6, 30, 2)
    assert out["prob"].shape == (n, h, 6)
    loc, scale, prob = model.predict_target(batch)
    assert loc.shape == scale.shape == (2, 6, 30, 2) and prob.shape == (2, 6)
    assert (scale > 1e-3).all() and torch.allclose(prob.sum(-1), torch.ones(2))
    assert torch.isfinite(loc).all()


def test_loss_decreases_on_fixed_batch() -> None:
    torch.manual_seed(0)
    batch = _batch(_scene(0), _scene(1))
    model = HPNet(hpnet_small(dropout=0.0), seed=1)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=1e-4)
    losses = []
    for _ in range(15):
        loss, parts = hpnet_loss(model(batch), batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert set(parts) == {"propose", "refine", "prob", "nll"}
    assert losses[-1] < 0.8 * losses[0] and losses[-1] < min(losses[:5])


@pytest.mark.parametrize("config", [hpnet_small(angle_cut_eps=STABLE_ANGLE_CUT_EPS),
                                    hpnet_official(hidden_dim=32, num_heads=4, angle_cut_eps=STABLE_ANGLE_CUT_EPS)])
def test_predict_target_invariant_to_rotation_and_translation(config) -> None:
    """With the named option `angle_cut_eps` the outputs do not depend on the scene's frame."""
    model = HPNet(config, seed=2).eval()
    scene = _scene(3, num_agents=5)
    moved = _transform_scene(scene, angle=2.1, shift=np.array([-350.0, 80.0]))
    a, b = model.predict_target(_batch(scene)), model.predict_target(_batch(moved))
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, atol=1e-4, rtol=1e-4)
    ya, yb = target_future(_batch(scene))[0], target_future(_batch(moved))[0]
    torch.testing.assert_close(ya, yb, atol=1e-4, rtol=0)


def test_official_branch_cut_is_the_default_and_is_not_rotation_invariant_on_collinear_steps() -> None:
    """The default is the official maths (angle_cut_eps = 0): there, a track's previous step lying exactly
    behind it gives atan2 = +π or −π by rounding, so a rotated copy of the scene can get other outputs.
    This is why the named option exists (docs/models.md)."""
    assert hpnet_official().angle_cut_eps == 0.0 and hpnet_small().angle_cut_eps == 0.0
    assert HPNet.from_preset("hpnet-small-stable").config == hpnet_small(angle_cut_eps=STABLE_ANGLE_CUT_EPS)
    model = HPNet(hpnet_small(), seed=2).eval()
    scene = _scene(3, num_agents=5)
    moved = _transform_scene(scene, angle=2.1, shift=np.array([-350.0, 80.0]))
    a, b = model.predict_target(_batch(scene)), model.predict_target(_batch(moved))
    assert float((a[0] - b[0]).abs().max()) > 1e-3


def test_invisible_steps_do_not_change_outputs() -> None:
    model = HPNet(hpnet_official(hidden_dim=32, num_heads=4), seed=3).eval()
    batch = _batch(_scene(4), _scene(5))
    changed = dict(batch)
    visible = batch["agent_visible_mask"]
    gen = torch.Generator().manual_seed(0)
    noise = torch.randn(batch["agent_position"].shape, generator=gen) * 50
    changed["agent_position"] = torch.where(visible[..., None], batch["agent_position"], noise)
    hidden = ~visible[:, :20]
    changed["agent_heading"] = torch.where(hidden, torch.randn(hidden.shape, generator=gen), batch["agent_heading"])
    changed["agent_length"] = torch.where(hidden, torch.rand(hidden.shape, generator=gen), batch["agent_length"])
    assert hidden.any()
    out_a, out_b = model(batch), model(changed)
    query_valid = visible[:, :20]
    for key in ("traj_propose", "traj_refine", "prob", "scale"):
        torch.testing.assert_close(out_a[key][query_valid], out_b[key][query_valid], atol=1e-5, rtol=1e-5)


def test_lane_khop_edges_on_chain() -> None:
    # chain 0 -> 1 -> ... -> 6 (successors); lane 2 has lane 5 as left neighbour
    lines = [np.stack([np.linspace(10 * j, 10 * j + 10, 5), np.zeros(5)], -1) for j in range(7)]
    succ = [((100 + j + 1,) if j < 6 else ()) for j in range(7)]
    left = [-1, -1, 105, -1, -1, -1, -1]
    sample = hpnet_sample(Scene(**{**_scene(0).__dict__, "lanes": _lanes(lines, succ, left)}))
    assert sample["lane_predecessor_edge_index"].T.tolist() == [[j, j + 1] for j in range(6)]
    assert sample["lane_successor_edge_index"].T.tolist() == [[j + 1, j] for j in range(6)]
    assert sample["lane_adjacent_edge_index"].T.tolist() == [[5, 2]]
    model = HPNet(hpnet_small())
    index, hop, one_hot = model.MapEncoder.lane_edges(collate_hpnet([sample]))
    got = {(int(s), int(d), int(h), int(t.argmax())) for s, d, h, t in zip(index[0], index[1], hop, one_hot)}
    expected = {(5, 2, 1, 0)}
    expected |= {(a, a + h, h, 1) for h in range(1, 5) for a in range(7 - h)}  # predecessor h hops back
    expected |= {(a + h, a, h, 2) for h in range(1, 5) for a in range(7 - h)}  # successor h hops ahead
    assert got == expected and index.shape[1] == len(expected)


def test_reachable_edges_dedups_walks() -> None:
    # diamond 0->1, 0->2, 1->3, 2->3 plus a duplicate edge: hop 2 is {(0, 3)} once
    edges = torch.tensor([[0, 0, 1, 2, 1], [1, 2, 3, 3, 3]])
    hops = reachable_edges(edges, 3, 4)
    assert hops[0].T.tolist() == [[0, 1], [0, 2], [1, 3], [2, 3]]
    assert hops[1].T.tolist() == [[0, 3]]
    assert hops[2].shape == (2, 0)


def test_collate_offsets_two_scenes() -> None:
    s0, s1 = _scene(0, num_agents=4, num_lanes=3), _scene(1, num_agents=5, num_lanes=2)
    a, b = hpnet_sample(s0), hpnet_sample(s1)
    batch = collate_hpnet([a, b])
    na, la, ca = len(a["agent_position"]), len(a["lane_length"]), len(a["centerline_length"])
    assert batch["agent_index"].tolist() == [a["agent_index"], na + b["agent_index"]]
    assert batch["agent_ptr"].tolist() == [0, na, na + len(b["agent_position"])]
    assert batch["lane_ptr"].tolist() == [0, la, la + 2]
    assert batch["agent_batch"].tolist() == [0] * na + [1] * len(b["agent_position"])
    assert batch["lane_batch"].tolist() == [0] * la + [1] * 2
    c2l = batch["centerline_to_lane_edge_index"]
    assert c2l[:, ca:].tolist() == (b["centerline_to_lane_edge_index"] + np.array([[ca], [la]])).tolist()
    assert batch["lane_predecessor_edge_index"].tolist() == [[0, 1, la + 0], [1, 2, la + 1]]
    assert batch["origin"].dtype == torch.float64 and batch["origin"].shape == (2, 2)


def test_features_hand_computed() -> None:
    scene = _scene(0)
    line = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0], [3.0, 12.0]]) + 1000.0
    lanes = _lanes([line], [()])
    pos = np.zeros((2, 50, 2))
    pos[0, :, 1] = np.arange(50) * 0.5  # target drives north at 5 m/s
    pos[1, :, 0] = np.arange(50) * -1.0  # other drives west
    valid = np.ones((2, 50), bool)
    valid[1, 5] = False
    pos[1, 5] = 0.0
    scene = Scene(**{**scene.__dict__, "positions": pos, "valid": valid, "track_ids": np.array(["a", "b"]),
                     "object_types": np.array(["AGENT", "AV"]), "lanes": lanes})
    s = hpnet_sample(scene)
    np.testing.assert_allclose(s["origin"], [0.0, 9.5])
    np.testing.assert_allclose(s["lane_position"], [[1003.0, 1004.0 - 9.5]], atol=1e-3)
    np.testing.assert_allclose(s["lane_heading"], [math.pi / 2], atol=1e-6)
    np.testing.assert_allclose(s["lane_length"], [13.0], atol=1e-5)
    np.testing.assert_allclose(s["centerline_length"], [5.0, 6.0, 2.0], atol=1e-5)
    np.testing.assert_allclose(s["agent_length"][0], [0.0] + [0.5] * 19, atol=1e-6)
    np.testing.assert_allclose(s["agent_heading"][0], [math.pi / 2] * 20, atol=1e-6)  # step 0 carried
    assert s["agent_length"][1, 5] == 0 and s["agent_length"][1, 6] == 0  # both steps needed
    np.testing.assert_allclose(s["agent_heading"][1], [math.pi] * 20, atol=1e-6)
    official = hpnet_sample(scene, heading_fill="zero")
    assert official["agent_heading"][0, 0] == 0 and official["agent_heading"][1, 6] == 0
    y, valid_future = target_future(collate_hpnet([s]))
    np.testing.assert_allclose(y[0, :, 0].numpy(), 0.5 * np.arange(1, 31), atol=1e-4)  # ahead = +x
    np.testing.assert_allclose(y[0, :, 1].numpy(), 0.0, atol=1e-4)
    assert valid_future.all()


def test_features_reject_bad_input() -> None:
    scene = _scene(0)
    bad_lane = _lanes([np.array([[0.0, 0.0]])], [()])
    with pytest.raises(DataError, match="test.csv.*fewer than 2 points"):
        hpnet_sample(Scene(**{**scene.__dict__, "lanes": bad_lane}))
    valid = scene.valid.copy()
    valid[0, 19] = False
    with pytest.raises(DataError, match="not observed"):
        hpnet_sample(Scene(**{**scene.__dict__, "valid": valid}))


def test_flip_augmentation_is_seeded_and_involutive() -> None:
    sample = hpnet_sample(_scene(0))
    once = augment(sample, np.random.default_rng(0), flip_p=1.0)
    np.testing.assert_allclose(once["agent_position"][..., 0], -sample["agent_position"][..., 0])
    twice = augment(once, np.random.default_rng(1), flip_p=1.0)
    for key in ("agent_position", "lane_position", "centerline_position"):
        np.testing.assert_allclose(twice[key], sample[key], atol=1e-6)
    for key in ("agent_heading", "lane_heading"):
        diff = (twice[key] - sample[key] + math.pi) % (2 * math.pi) - math.pi
        np.testing.assert_allclose(diff, 0.0, atol=1e-5)
    occluded = [augment(sample, np.random.default_rng(7), 0.0, 0.2, 0.5) for _ in range(2)]
    np.testing.assert_array_equal(occluded[0]["agent_visible_mask"], occluded[1]["agent_visible_mask"])
    assert occluded[0]["agent_visible_mask"].sum() < sample["agent_visible_mask"].sum()
    hidden = ~occluded[0]["lane_visible_mask"]
    assert hidden.sum() == 2 and not hidden[occluded[0]["lane_predecessor_edge_index"][0]].any()


def test_predict_mask_needs_consecutive_visible_steps() -> None:
    visible = torch.tensor([[True, True, False, True, True, True]])
    assert predict_mask(visible, 2).tolist() == [[False, True, False, False, True, True]]
    assert predict_mask(visible, 3).tolist() == [[False, False, False, False, False, True]]


def test_lane_checkpointing_gives_same_loss_and_gradients() -> None:
    batch = _batch(_scene(0), _scene(1))
    results = []
    for flag in (False, True):
        model = HPNet(hpnet_small(dropout=0.0, checkpoint_lanes=flag), seed=4).train()
        loss, _ = hpnet_loss(model(batch), batch)
        loss.backward()
        results.append((loss.detach(), model.Backbone.l2m_emb_layer.mlp[0].weight.grad.clone()))
    torch.testing.assert_close(results[0][0], results[1][0])
    torch.testing.assert_close(results[0][1], results[1][1])


def test_registry_entry_points() -> None:
    model = HPNet.from_preset("hpnet-small", dropout=0.0)
    assert model.config.dropout == 0.0 and model.config.num_historical_steps == 10
    with pytest.raises(ValueError, match="unknown HPNet preset"):
        HPNet.from_preset("hpnet-huge")
