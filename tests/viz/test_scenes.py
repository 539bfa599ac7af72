"""viz/scenes.py: the city × stratum gallery of scenes (`fltp viz scenes DATA`) and `plot_scenes`."""

from __future__ import annotations

import shutil
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest
from matplotlib.collections import LineCollection
from support.sample_data import SAMPLE_CSVS
from typer.testing import CliRunner

from fltp_flower.data.scene import NO_LANE, NUM_STEPS, LaneMap, Scene
from viz.cli import viz_app
from viz.scenes import (
    HALF_WINDOW,
    INTERSECTION_LANE,
    LANE,
    OTHERS,
    figure_pixels,
    pick_scenes,
    plot_scenes,
    scene_title,
    scenes_figure,
)


def _png(path: Path) -> np.ndarray:
    assert path.is_file() and path.stat().st_size > 0
    image = mpimg.imread(path)
    assert image[..., :3].std() > 0.02  # not a uniform canvas
    return image


@pytest.fixture
def sample_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A dozen real sample CSVs as train, two as val (no map folder); derived files under tmp."""
    files = sorted(SAMPLE_CSVS.glob("*.csv"))
    if len(files) < 14:
        pytest.skip(f"real Argoverse sample CSVs absent ({SAMPLE_CSVS})")
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "home"))
    root = tmp_path / "argoverse"
    for split, chosen in (("train", files[:12]), ("val", files[12:14])):
        (root / split / "data").mkdir(parents=True)
        for f in chosen:
            shutil.copy(f, root / split / "data" / f.name)
    return root


def test_the_cli_writes_a_city_by_stratum_gallery_of_the_sample(sample_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "figs" / "scenes.png"
    args = ["scenes", str(sample_root), "--out", str(out), "--per-cell", "2", "--seed", "0"]
    result = CliRunner().invoke(viz_app, args)
    assert result.exit_code == 0, result.output
    assert f"wrote {out}" in result.output
    cities = {
        pd.read_csv(f, usecols=["CITY_NAME"])["CITY_NAME"].iloc[0] for f in sample_root.glob("*/data/*.csv")
    }
    image = _png(out)
    assert figure_pixels(2, 6) == (2 * 300 + 48, 6 * 300)  # 2.5-inch panels at 120 dpi, a one-row legend band
    assert image.shape[:2] == figure_pixels(len(cities), 3 * 2)  # a row per city, 2 columns per stratum
    again = tmp_path / "again.png"
    assert CliRunner().invoke(viz_app, [*args[:2], "--out", str(again), "--per-cell", "2"]).exit_code == 0
    assert again.read_bytes() == out.read_bytes()  # same seed, same picks, same pixels


def test_pick_scenes_draws_each_cell_from_its_sorted_keys() -> None:
    meta = pd.DataFrame(
        {
            "seq_id": ["9", "3", "5", "1", "7", "2", "4", "4"],
            "split": ["train"] * 7 + ["val"],
            "city": ["A"] * 5 + ["B"] * 3,
            "stratum": ["E"] * 5 + ["H", "M", "M"],
            "kappa": np.arange(8, dtype=float),
        }
    )
    picks = pick_scenes(meta, per_cell=2, seed=3)
    assert list(picks) == [(c, s) for c in "AB" for s in "EMH"]
    keys = ["1", "3", "5", "7", "9"]
    want = [keys[i] for i in np.random.default_rng(3).choice(5, size=2, replace=False)]
    assert list(picks[("A", "E")]["seq_id"]) == want
    assert picks[("A", "M")].empty and list(picks[("B", "H")]["seq_id"]) == ["2"]
    assert list(zip(picks[("B", "M")]["seq_id"], picks[("B", "M")]["split"])) == [
        ("4", "train"),
        ("4", "val"),
    ]
    assert scene_title("MIA", "E", "123", 4.24) == "MIA · E · seq 123 · κ 4.2"


def _scene(seq_id: str, origin: tuple[float, float]) -> Scene:
    """AGENT driving +x at 10 m/s through (origin) at step 19, an AV behind it, a parked car, a car that only
    appears in the future, and two lanes (one in an intersection)."""
    t = np.arange(NUM_STEPS) * 0.1
    ox, oy = origin
    agent = np.stack([ox + 10.0 * (t - 1.9), np.full(NUM_STEPS, oy)], axis=1)
    av = agent - (15.0, 3.5)
    parked = np.tile([ox + 20.0, oy + 8.0], (NUM_STEPS, 1))
    late = agent + (0.0, -30.0)
    positions = np.stack([av, agent, parked, late])
    valid = np.ones((4, NUM_STEPS), bool)
    valid[3, :30] = False
    xs = np.linspace(ox - 80, ox + 80, 17)
    lanes = LaneMap(
        lane_ids=np.array([1, 2]),
        centerlines=(
            np.stack([xs, np.full_like(xs, oy)], axis=1),
            np.stack([np.full(9, ox + 30.0), np.linspace(oy - 40, oy + 40, 9)], axis=1),
        ),
        is_intersection=np.array([False, True]),
        turn_direction=np.zeros(2, np.int8),
        has_traffic_control=np.zeros(2, bool),
        left_neighbor=np.full(2, NO_LANE),
        right_neighbor=np.full(2, NO_LANE),
        predecessors=((), ()),
        successors=((), ()),
    )
    return Scene(
        seq_id,
        "TOY",
        t,
        np.array(["av", "agent", "parked", "late"]),
        np.array(["AV", "AGENT", "OTHERS", "OTHERS"]),
        positions,
        valid,
        agent_index=1,
        av_index=0,
        lanes=lanes,
    )


def test_plot_scenes_draws_hand_made_scenes(tmp_path: Path) -> None:
    scenes = [_scene("1", (100.0, -50.0)), _scene("2", (5000.0, 2000.0))]
    titles = ["TOY · E · seq 1 · κ 1.0", "TOY · H · seq 2 · κ 7.5"]
    out = plot_scenes(scenes, titles, tmp_path / "two.png", ncols=2)
    assert _png(out).shape[:2] == figure_pixels(1, 2, lanes=True)

    fig = scenes_figure(scenes, titles, ncols=1)
    assert len(fig.axes) == 2 and [ax.get_title() for ax in fig.axes] == titles
    ax = fig.axes[1]
    assert ax.get_xlim() == pytest.approx((5000 - HALF_WINDOW, 5000 + HALF_WINDOW))
    assert ax.get_ylim() == pytest.approx((2000 - HALF_WINDOW, 2000 + HALF_WINDOW))
    assert ax.get_aspect() == 1.0
    lanes = [c for c in ax.collections if isinstance(c, LineCollection)]
    colours = {tuple(np.round(c.get_colors()[0], 3)) for c in lanes}
    from matplotlib.colors import to_rgba

    assert {tuple(np.round(to_rgba(LANE), 3)), tuple(np.round(to_rgba(INTERSECTION_LANE), 3))} <= colours
    dots = [c for c in ax.collections if not isinstance(c, LineCollection)]
    assert len(dots) == 1 and dots[0].get_offsets().tolist() == [
        [5020.0, 2008.0]
    ]  # the parked car; not `late`
    assert tuple(dots[0].get_facecolors()[0]) == pytest.approx(to_rgba(OTHERS))
    future = [line for line in ax.get_lines() if line.get_linestyle() == "--"]
    assert len(future) == 1 and future[0].get_xdata()[0] == pytest.approx(5000.0)  # starts at step 19
    with pytest.raises(ValueError, match="2 scenes but 1 titles"):
        scenes_figure(scenes, titles[:1], ncols=2)


def test_an_unknown_data_folder_is_a_one_line_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLTP_DATA_HOME", str(tmp_path / "home"))
    missing, out = tmp_path / "no-such-root", tmp_path / "scenes.png"
    result = CliRunner().invoke(viz_app, ["scenes", str(missing), "--out", str(out)])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and str(missing) in lines[0] and lines[0].startswith("error:")
    assert not out.exists() and not list(tmp_path.glob("*.png*"))
