"""The run's `.rrd`: scenes from real HiVT samples, predictions of a real (untrained) HiVT-64, read back."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fltp_flower.recording.rerun_blueprint import MODE_COLORS, metric_path, scene_path
from fltp_flower.recording.rerun_log import (
    RerunRecorder,
    ellipse_strips,
    pick_scenes,
    record_round,
    scene_view_from_sample,
    target_to_scene,
)
from fltp_flower.recording.rerun_scenes import through_junction
from viz.load import read_rrd


@pytest.fixture(scope="module")
def val(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict], list[str], object, list[dict]]:
    """The tiny synthetic corpus's validation samples (HiVT features), their strata, the hivt-64 family, and
    HPNet samples of three of them."""
    from fltp_flower.corpus import ensure_manifest, open_corpus, samples
    from fltp_flower.models.registry import model_family

    old = os.environ.get("FLTP_DATA_HOME")
    os.environ["FLTP_DATA_HOME"] = str(tmp_path_factory.mktemp("data"))
    try:
        corpus = open_corpus("synthetic:tiny")
        manifest = ensure_manifest(corpus, 3, 0.5, 0, 18)
        family = model_family("hivt-64")
        ids = [s for st in "EMH" for s in manifest.validation[st]]
        strata = [st for st in "EMH" for _ in manifest.validation[st]]
        got = samples(corpus, family, ids, "val")
    finally:
        if old is None:
            os.environ.pop("FLTP_DATA_HOME")
        else:
            os.environ["FLTP_DATA_HOME"] = old
    assert [s["seq_id"] for s in got] == ids
    hpnet = samples(corpus, model_family("hpnet-small"), ids[::6], "val")  # one per stratum
    return got, strata, family, hpnet


def _unflip(points: list) -> np.ndarray:
    a = np.asarray(points, np.float64)
    return a * np.array([1.0, -1.0])


def _hand_to_scene(local: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """x = ox + c·u − s·v, y = oy + s·u + c·v (rotation by +heading), written out by hand."""
    c, s = np.cos(heading), np.sin(heading)
    u, v = local[..., 0], local[..., 1]
    return np.stack([origin[0] + c * u - s * v, origin[1] + s * u + c * v], -1)


def test_target_frame_maps_back_onto_the_ground_truth(val) -> None:
    samples, strata, family, _ = val
    batch = family.collate(samples)
    model = family.build(dropout=0.0).eval()
    with torch.no_grad():
        pred = family.predict_target(model, batch)
    for b, sample in enumerate(samples):
        view = scene_view_from_sample(sample, strata[b])
        a = sample["agent_index"]
        valid = ~sample["padding_mask"][a, 20:]
        back = target_to_scene(pred.y[b].numpy()[valid], view["target_origin"], view["target_heading"])
        np.testing.assert_allclose(back, sample["positions"][a, 20:][valid], atol=1e-4)
        np.testing.assert_allclose(view["target_future"], sample["positions"][a, 20:][valid])
        assert view["target_history"].shape[0] == (~sample["padding_mask"][a, :20]).sum()
        # lane polylines cover every lane vector exactly once
        assert sum(len(lane) - 1 for lane in view["lanes"]) == len(sample["lane_vectors"])


def test_hpnet_samples_give_the_same_kind_of_view(val) -> None:
    from fltp_flower.models.registry import model_family

    hivt_samples, _, _, samples = val
    family = model_family("hpnet-small")
    batch = family.collate(samples)
    with torch.no_grad():
        pred = family.predict_target(family.build(dropout=0.0).eval(), batch)
    assert pred.loc.shape[2:] == (30, 2)
    by_id = {s["seq_id"]: s for s in hivt_samples}
    for b, sample in enumerate(samples):
        view = scene_view_from_sample(sample, "M")
        a = sample["agent_index"]
        valid = sample["agent_visible_mask"][a, 20:]
        back = target_to_scene(pred.y[b].numpy()[valid], view["target_origin"], view["target_heading"])
        np.testing.assert_allclose(back, sample["agent_position"][a, 20:][valid], atol=1e-3)
        assert sum(len(lane) - 1 for lane in view["lanes"]) == len(sample["centerline_position"])
        # the same scene through HiVT: same track lengths, same path up to a rigid motion (distances kept)
        other = scene_view_from_sample(by_id[sample["seq_id"]], "M")
        assert len(other["target_future"]) == len(view["target_future"])
        np.testing.assert_allclose(
            np.linalg.norm(np.diff(view["target_future"], axis=0), axis=1),
            np.linalg.norm(np.diff(other["target_future"], axis=0), axis=1),
            atol=1e-3,
        )


def test_lane_vectors_chain_into_polylines() -> None:
    sample = {
        "lane_positions": np.array([[0, 0], [1, 0], [5, 5]], np.float32),
        "lane_vectors": np.array([[1, 0], [1, 0], [0, 2]], np.float32),
        "positions": np.zeros((1, 50, 2), np.float32),
        "padding_mask": np.zeros((1, 50), bool),
        "rotate_angles": np.zeros(1, np.float32),
        "agent_index": 0,
        "seq_id": "s",
    }
    lanes = scene_view_from_sample(sample, "E")["lanes"]
    assert [lane.tolist() for lane in lanes] == [[[0, 0], [1, 0], [2, 0]], [[5, 5], [5, 7]]]


def test_ellipse_axes_follow_the_target_heading() -> None:
    ring = ellipse_strips(np.array([[10.0, 0.0]]), np.array([[2.0, 1.0]]), heading=np.pi / 2, segments=4)
    # phi = 0 -> +2 along the target's x axis, which points along scene +y; phi = pi/2 -> 1 along scene -x
    np.testing.assert_allclose(ring[0, 0], [10.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(ring[0, 1], [9.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ring[0, 0], ring[0, -1], atol=1e-12)


def _straight_sample(seq_id: int, junction_at: float | None) -> dict:
    """A HiVT-like sample: the focal agent drives along x from -19 m to +30 m; one lane vector of 1 m starts at
    (junction_at, 10) (far from the path) or, when `junction_at` is set, at (junction_at, 0.5) and is flagged
    as an intersection lane."""
    pos = np.zeros((1, 50, 2))
    pos[0, :, 0] = np.arange(50) - 19.0
    x = 100.0 if junction_at is None else junction_at
    y = 10.0 if junction_at is None else 0.5
    return {
        "seq_id": str(seq_id), "agent_index": 0, "positions": pos, "padding_mask": np.zeros((1, 50), bool),
        "lane_positions": np.array([[x, y]]), "lane_vectors": np.array([[1.0, 0.0]]),
        "is_intersections": np.array([junction_at is not None], np.uint8),
    }


def test_through_junction_reads_the_focal_future_and_the_intersection_flags() -> None:
    assert through_junction(_straight_sample(0, 12.0))  # ahead on the path, 0.5 m aside
    assert not through_junction(_straight_sample(0, None))
    assert not through_junction(_straight_sample(0, -10.0))  # behind: on the history, not the future
    unflagged = _straight_sample(0, 12.0) | {"is_intersections": np.array([0], np.uint8)}
    assert not through_junction(unflagged)


def test_pick_scenes_is_seeded_spans_the_strata_and_opens_on_a_hard_junction() -> None:
    strata = ["E"] * 5 + ["M"] * 5 + ["H"] * 5
    samples = [_straight_sample(i, None) for i in range(15)]
    picked = pick_scenes(samples, strata, 6, seed=3)
    assert picked == pick_scenes(samples, strata, 6, seed=3)
    assert [strata[i] for i in picked] == ["H", "M", "E", "H", "M", "E"]
    for junction in (10, 14):  # whichever Hard scene drives through a junction is the first one recorded
        with_one = [*samples[:junction], _straight_sample(junction, 12.0), *samples[junction + 1 :]]
        first = pick_scenes(with_one, strata, 6, seed=3)
        assert first[0] == junction
        assert [strata[i] for i in first] == ["H", "M", "E", "H", "M", "E"]
        assert first[1:3] == picked[1:3]  # the other strata's choice is unchanged
    assert len(set(picked)) == 6
    assert any(pick_scenes(samples, strata, 6, seed=s) != picked for s in range(4, 10))
    assert sorted(pick_scenes(samples[:4], strata[:4], 10, seed=0)) == [0, 1, 2, 3]


def test_recording_holds_the_scenes_modes_and_metrics_the_model_produced(val, tmp_path: Path) -> None:
    samples, strata, family, _ = val
    chosen = pick_scenes(samples, strata, 3, seed=1)
    views = [scene_view_from_sample(samples[i], strata[i]) for i in chosen]
    path = tmp_path / "recording.rrd"
    recorder = RerunRecorder(path, views, recording_id="t-1", log_time=False)
    model = family.build(dropout=0.1)
    model.train()
    expected, metrics = {}, {}
    for rnd in range(3):
        torch.manual_seed(rnd)
        with torch.no_grad():
            for p in model.parameters():
                p.add_(0.05 * torch.randn_like(p))  # the "global model" changes every round
        metrics[rnd] = {"minADE": 1.0 + rnd, "minFDE/H": 3.5 - rnd, "MR": 0.25}
        record_round(
            recorder,
            family,
            model,
            samples,
            rnd,
            metrics=metrics[rnd],
            rules={4: "loss", 7: "loss", 2: "random"} if rnd else {1: "random"},
        )
        assert model.training  # mode restored
        model.eval()
        with torch.no_grad():
            pred = family.predict_target(model, family.collate([samples[i] for i in chosen]))
        model.train()
        expected[rnd] = pred
    recorder.close()

    rows = read_rrd(path)
    for b, i in enumerate(chosen):
        base, view = scene_path(samples[i]["seq_id"]), views[b]
        static = rows[f"{base}/target/gt_future"]
        assert static[0]["round"] is None
        np.testing.assert_allclose(
            _unflip(static[0]["LineStrips2D:strips"][0]), view["target_future"], atol=1e-4
        )
        assert len(rows[f"{base}/map/lanes"][0]["LineStrips2D:strips"]) == len(view["lanes"])
        modes = {r["round"]: r for r in rows[f"{base}/pred/modes"]}
        probs = {r["round"]: r["probability"] for r in rows[f"{base}/pred/modes"]}
        assert sorted(modes) == [0, 1, 2]
        for rnd, pred in expected.items():
            strips = _unflip(modes[rnd]["LineStrips2D:strips"])  # (K, 31, 2)
            want = _hand_to_scene(pred.loc[b].double().numpy(), view["target_origin"], view["target_heading"])
            np.testing.assert_allclose(strips[:, 1:], want, atol=2e-3)
            np.testing.assert_allclose(
                strips[:, 0], np.broadcast_to(view["target_origin"], (6, 2)), atol=1e-4
            )
            np.testing.assert_allclose(probs[rnd], pred.prob[b].numpy(), rtol=1e-5)
            radii = np.asarray(modes[rnd]["LineStrips2D:radii"])
            assert np.argmax(radii) == int(pred.prob[b].argmax())  # width grows with probability
            np.testing.assert_allclose(_unflip(modes[rnd]["Points2D:positions"]), want[:, -1], atol=2e-3)
            packed = [
                (int(c) >> 24, (int(c) >> 16) & 255, (int(c) >> 8) & 255)
                for c in modes[rnd]["LineStrips2D:colors"]
            ]
            assert packed == [tuple(int(x) for x in c) for c in MODE_COLORS[:6]]
        assert len(rows[f"{base}/pred/uncertainty"][0]["LineStrips2D:strips"]) == 6 * 3
        assert not np.allclose(probs[0], probs[2])  # rounds really differ
    for name in ("minADE", "minFDE/H", "MR"):
        got = {r["round"]: r["Scalars:scalars"][0] for r in rows[metric_path(name)] if r["round"] is not None}
        assert got == {rnd: metrics[rnd][name] for rnd in range(3)}
    loss = {
        r["round"]: r["Scalars:scalars"][0] for r in rows["/selection/count/loss"] if r["round"] is not None
    }
    assert loss == {1: 2.0, 2: 2.0}
    text = {r["round"]: r["TextDocument:text"][0] for r in rows["/selection/text"]}
    assert "| 7 | loss |" in text[2] and "| 1 | random |" in text[0]


_CRASH = """
import os, signal, sys, numpy as np
from fltp_flower.recording.rerun_log import RerunRecorder
view = {"seq_id": "s", "stratum": "E", "lanes": [], "agent_histories": [],
        "agent_positions": np.zeros((0, 2)),
        "target_history": np.zeros((3, 2)), "target_future": np.ones((3, 2)), "target_origin": np.zeros(2),
        "target_heading": 0.0}
rec = RerunRecorder(sys.argv[1], [view], recording_id="crash", log_time=False)
for r in range(3):
    rec.log_metrics(r, {"minADE": float(r)})
    rec.flush()
rec.log_metrics(3, {"minADE": 3.0})  # the round in progress, not flushed
os.kill(os.getpid(), signal.SIGKILL)
"""


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_a_killed_run_keeps_every_flushed_round(tmp_path: Path) -> None:
    path = tmp_path / "crash.rrd"
    proc = subprocess.run(
        [sys.executable, "-c", _CRASH, str(path)], capture_output=True, timeout=60, check=False
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    rounds = {r["round"] for r in read_rrd(path)[metric_path("minADE")] if r["round"] is not None}
    assert {0, 1, 2} <= rounds
