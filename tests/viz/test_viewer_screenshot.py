"""The real Rerun viewer (native, headless, Mesa lavapipe over Vulkan) opens a recording and draws the modes.

Needs `scripts/install-viewer-deps.sh` (mesa-vulkan-drivers); skipped with the reason otherwise.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from fltp_flower.recording.rerun_blueprint import MODE_COLORS
from fltp_flower.recording.rerun_log import RerunRecorder
from viz.screenshot import ViewerUnavailable, screenshot, viewer_problem

pytestmark = pytest.mark.slow


def _mode_pixels(png: Path) -> list[int]:
    """Pixels within 30 (RGB distance) of each mode colour, in the scene view (left 55 % of the window)."""
    image = mpimg.imread(png)[..., :3]
    rgb = (image * 255 if image.dtype != np.uint8 else image).astype(float)
    rgb = rgb[:, : int(rgb.shape[1] * 0.55)]
    return [int((np.linalg.norm(rgb - c.astype(float), axis=-1) < 30).sum()) for c in MODE_COLORS[:6]]


def _recording(path: Path) -> None:
    """One scene (straight road, target driving +x); modes fan out from round 1 on, metrics from round 0."""
    road = np.stack([np.linspace(-40, 60, 50), np.zeros(50)], -1)
    view = {
        "seq_id": "demo",
        "stratum": "H",
        "lanes": [road, road + [0, 3.5], road - [0, 3.5]],
        "agent_histories": [np.stack([np.linspace(-20, -5, 20), np.full(20, 3.5)], -1)],
        "agent_positions": np.array([[-5.0, 3.5]]),
        "target_history": np.stack([np.linspace(-19, 0, 20), np.zeros(20)], -1),
        "target_future": np.stack([np.linspace(1, 30, 30), np.zeros(30)], -1),
        "target_origin": np.zeros(2),
        "target_heading": 0.0,
    }
    t = np.arange(1, 31)[None, :, None] / 30.0
    angles = np.linspace(-0.6, 0.6, 6)[:, None, None]
    loc = (30 * t * np.concatenate([np.cos(angles), np.sin(angles)], -1))[None]  # (1, 6, 30, 2)
    with RerunRecorder(path, [view], recording_id="viewer-test") as rec:
        for rnd in range(3):
            if rnd:
                rec.log_predictions(rnd, ["demo"], loc, np.full_like(loc, 0.8), np.full((1, 6), 1 / 6))
            rec.log_metrics(rnd, {"minADE": 2.0 - 0.5 * rnd, "minFDE": 4.0 - rnd, "MR": 0.5})
            rec.flush()


def test_viewer_screenshot_shows_the_modes_at_the_chosen_round(tmp_path: Path) -> None:
    problem = viewer_problem()
    if problem:
        pytest.skip(problem)
    rrd = tmp_path / "recording.rrd"
    _recording(rrd)
    try:
        at_two = screenshot(
            rrd,
            tmp_path / "round2.png",
            round=2,
            ready=lambda png: sum(n > 30 for n in _mode_pixels(png)) >= 5,
        )
        at_zero = screenshot(rrd, tmp_path / "round0.png", round=0)
    except ViewerUnavailable as exc:
        pytest.skip(str(exc))
    at2, at0 = _mode_pixels(at_two), _mode_pixels(at_zero)
    assert sum(n > 30 for n in at2) >= 5, f"mode colours at round 2: {at2} pixels"
    assert sum(at0) < sum(at2) / 10, f"round 0 has no predictions, yet mode colours {at0} vs {at2}"
    image = mpimg.imread(at_two)
    assert image.shape[0] >= 600 and image[..., :3].std() > 0.05
