"""A gallery of scenes (`fltp viz scenes DATA`): rows = cities, columns = strata E / M / H, `per_cell` scenes each.

Each panel shows the lanes near the scene (intersection lanes in another shade), every OTHERS track's observed
part with a dot at its last observed position (so parked cars show), the AV, and the focal agent's observed
history (solid), its ground-truth future (dashed) and its current position (step 19). The view is a ±60 m
square centred on the focal agent's current position, in city-frame metres; what lies outside is clipped.
Pedestrians are not drawn apart: Argoverse v1 does not label them.

Scenes of a cell are picked with `numpy.random.default_rng(seed).choice` over the cell's sorted
(seq id, split) keys, a fresh generator per cell, so one cell's picks do not depend on the others.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.lines import Line2D

from fltp_flower.data.errors import DataError
from fltp_flower.data.scene import HISTORICAL_STEPS, Scene
from viz._style import Figure, plt, save_figure

STRATA = ("E", "M", "H")  # the columns of the gallery (fltp_flower.data.partition.STRATA)
HALF_WINDOW = 60.0  # metres either side of the focal agent's current position
PANEL_INCHES = 2.5  # each panel's square slot
LEGEND_FONT = 7.0  # points
HEADER_PAD, LEGEND_ROW = 0.22, 0.18  # inches: the legend band above the panels is PAD + ROW per legend row
DPI = 120  # PNG pixels per inch: a panel is 300 px, a one-row legend band 48 px
CURRENT = HISTORICAL_STEPS - 1  # the last observed step

LANE = "#aebbc9"
INTERSECTION_LANE = "#e3b778"
OTHERS = "#7d7d7d"
AV = "#2e9e44"
HISTORY = "#1f4fa3"
FUTURE = "#e0482c"

Slot = tuple[Scene, str] | str  # a scene and its title, or the text of an empty panel


def legend_labels(lanes: bool = False) -> list[str]:
    """The legend's entries (the two lane entries only when some panel has map lanes)."""
    return (["lane", "intersection lane"] if lanes else []) + [
        "others (observed)",
        "AV",
        "agent history",
        "agent future (GT)",
        "agent now (step 19)",
    ]


def _legend_columns(labels: Sequence[str], width: float) -> int:
    """How many legend entries fit side by side in `width` inches (a rough text-width estimate)."""
    sizes = sorted(((2.2 + 0.8 + 1.4) + 0.56 * len(text)) * LEGEND_FONT / 72 for text in labels)[::-1]
    fit = int(np.searchsorted(np.cumsum(sizes), width - 0.2, side="right"))
    return max(1, min(fit, len(labels)))


def header_inches(ncols: int, lanes: bool = False) -> float:
    labels = legend_labels(lanes)
    rows = -(-len(labels) // _legend_columns(labels, ncols * PANEL_INCHES))
    return HEADER_PAD + LEGEND_ROW * rows


def figure_pixels(nrows: int, ncols: int, lanes: bool = False, dpi: int = DPI) -> tuple[int, int]:
    """(height, width) in pixels of a grid of `nrows` × `ncols` panels saved at `dpi` (`lanes`: some panel
    has map lanes, which adds two legend entries)."""
    height = nrows * PANEL_INCHES + header_inches(ncols, lanes)
    return round(height * dpi), round(ncols * PANEL_INCHES * dpi)


def scene_title(city: str, stratum: str, seq_id: str, kappa: float, split: str = "train") -> str:
    """'CITY · E · seq 123 · κ 4.2' (a non-train scene gets its split appended: ids repeat across splits)."""
    title = f"{city} · {stratum} · seq {seq_id} · κ {kappa:.1f}"
    return title if split == "train" else f"{title} · {split}"


# ----------------------------------------------------------------------------------------------- one panel
def _window(scene: Scene) -> tuple[float, float]:
    centre = scene.positions[scene.agent_index, CURRENT]
    return float(centre[0]), float(centre[1])


def _lanes_in_window(scene: Scene, cx: float, cy: float, half: float) -> tuple[list, list]:
    """Centerlines with a point inside the (slightly enlarged) window: (plain, intersection)."""
    plain, crossing = [], []
    reach = half * 1.2
    for line, inter in zip(scene.lanes.centerlines, scene.lanes.is_intersection):
        line = np.asarray(line, np.float64)
        if line.shape[0] and (np.abs(line - (cx, cy)) <= reach).all(axis=1).any():
            (crossing if inter else plain).append(line)
    return plain, crossing


def _observed(scene: Scene, row: int) -> np.ndarray:
    keep = scene.valid[row, : CURRENT + 1]
    return scene.positions[row, : CURRENT + 1][keep]


def draw_scene(ax: Axes, scene: Scene, title: str, half: float = HALF_WINDOW) -> None:
    """One panel: lanes, OTHERS, AV and the focal agent, ±`half` m around the focal agent at step 19."""
    cx, cy = _window(scene)
    plain, crossing = _lanes_in_window(scene, cx, cy, half)
    if plain:
        ax.add_collection(LineCollection(plain, colors=LANE, linewidths=0.8, zorder=1))
    if crossing:
        ax.add_collection(LineCollection(crossing, colors=INTERSECTION_LANE, linewidths=0.8, zorder=1))

    others = [r for r in range(scene.num_agents) if scene.object_types[r] == "OTHERS"]
    tracks = [t for t in (_observed(scene, r) for r in others) if t.shape[0]]
    moving = [t for t in tracks if t.shape[0] > 1]
    if moving:
        ax.add_collection(LineCollection(moving, colors=OTHERS, linewidths=0.6, zorder=2))
    if tracks:
        last = np.array([t[-1] for t in tracks])
        ax.scatter(last[:, 0], last[:, 1], s=5, color=OTHERS, linewidths=0, zorder=3)

    if 0 <= scene.av_index < scene.num_agents and scene.av_index != scene.agent_index:
        av = _observed(scene, scene.av_index)
        if av.shape[0]:
            ax.plot(av[:, 0], av[:, 1], color=AV, linewidth=1.1, zorder=4)
            ax.plot(*av[-1], marker="s", markersize=3.2, color=AV, zorder=5)

    row = scene.agent_index
    valid = scene.valid[row]
    past = scene.positions[row, : CURRENT + 1][valid[: CURRENT + 1]]
    future = scene.positions[row, CURRENT:][valid[CURRENT:]]  # starts at the current step: no gap
    if future.shape[0] > 1:
        ax.plot(future[:, 0], future[:, 1], color=FUTURE, linewidth=1.3, linestyle=(0, (3, 1.6)), zorder=6)
    if past.shape[0]:
        ax.plot(past[:, 0], past[:, 1], color=HISTORY, linewidth=1.6, zorder=7)
    ax.plot(
        cx,
        cy,
        marker="o",
        markersize=4.2,
        markerfacecolor="white",
        markeredgecolor=HISTORY,
        markeredgewidth=1.3,
        zorder=8,
    )

    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cy - half, cy + half)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_color("#bbbbbb")
        spine.set_linewidth(0.6)
    _scale_bar(ax, cx - half, cy - half, half)
    ax.set_title(title, fontsize=7.5, pad=2.5)


def _scale_bar(ax: Axes, x0: float, y0: float, half: float) -> None:
    length = 20.0 if half >= 30 else 5.0
    x, y = x0 + 0.06 * half, y0 + 0.07 * half
    ax.plot([x, x + length], [y, y], color="#333333", linewidth=1.2, solid_capstyle="butt", zorder=9)
    ax.text(
        x + length / 2,
        y + 0.03 * half,
        f"{length:g} m",
        ha="center",
        va="bottom",
        fontsize=5.5,
        color="#333333",
        zorder=9,
    )


def _empty(ax: Axes, text: str) -> None:
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_color("#dddddd")
        spine.set_linestyle((0, (2, 2)))
    ax.set_aspect("equal", adjustable="box")
    ax.text(0.5, 0.5, text, ha="center", va="center", fontsize=7.5, color="#999999", transform=ax.transAxes)


# ------------------------------------------------------------------------------------------------- figures
def _legend_handles(lanes: bool) -> list[Line2D]:
    handles = []
    if lanes:
        handles += [
            Line2D([], [], color=LANE, linewidth=1.2),
            Line2D([], [], color=INTERSECTION_LANE, linewidth=1.2),
        ]
    handles += [
        Line2D([], [], color=OTHERS, linewidth=0.8, marker="o", markersize=2.5),
        Line2D([], [], color=AV, linewidth=1.1, marker="s", markersize=3),
        Line2D([], [], color=HISTORY, linewidth=1.6),
        Line2D([], [], color=FUTURE, linewidth=1.3, linestyle=(0, (3, 1.6))),
        Line2D(
            [],
            [],
            linestyle="none",
            marker="o",
            markersize=4.2,
            markerfacecolor="white",
            markeredgecolor=HISTORY,
            markeredgewidth=1.3,
        ),
    ]
    for handle, label in zip(handles, legend_labels(lanes)):
        handle.set_label(label)
    return handles


def grid_figure(slots: Sequence[Slot], ncols: int, group: int | None = None) -> Figure:
    """Panels in row-major order, `ncols` per row; a string slot is an empty panel showing that text. With
    `group`, a thin vertical rule separates every `group` columns (the strata of the gallery)."""
    if not slots:
        raise ValueError("no scenes to draw")
    ncols = max(1, min(int(ncols), len(slots)))
    nrows = -(-len(slots) // ncols)
    lanes = any(not isinstance(s, str) and len(s[0].lanes) for s in slots)
    header = header_inches(ncols, lanes)
    height, width = nrows * PANEL_INCHES + header, ncols * PANEL_INCHES
    fig, axes = plt.subplots(nrows, ncols, figsize=(width, height), squeeze=False)
    margin = 0.08  # inches around the grid
    fig.subplots_adjust(
        left=margin / width,
        right=1 - margin / width,
        bottom=margin / height,
        top=1 - header / height,
        wspace=0.05,
        hspace=0.12,
    )
    for ax, slot in zip(axes.flat, slots):
        if isinstance(slot, str):
            _empty(ax, slot)
        else:
            draw_scene(ax, *slot)
    for ax in list(axes.flat)[len(slots) :]:
        ax.set_axis_off()
    if group and 0 < group < ncols:
        for col in range(group, ncols, group):
            left, right = (
                axes[0, col - 1].get_position(original=True),
                axes[0, col].get_position(original=True),
            )
            x = 0.5 * (left.x1 + right.x0)
            fig.add_artist(
                Line2D(
                    [x, x],
                    [margin / height, 1 - header / height],
                    color="#cccccc",
                    linewidth=0.8,
                    transform=fig.transFigure,
                )
            )
    handles = _legend_handles(lanes)
    fig.legend(
        handles=handles,
        loc="center",
        ncol=_legend_columns(legend_labels(lanes), width),
        fontsize=LEGEND_FONT,
        frameon=False,
        bbox_to_anchor=(0.5, 1 - 0.5 * header / height),
        handlelength=2.2,
        handletextpad=0.8,
        columnspacing=1.4,
        labelspacing=0.3,
    )
    return fig


def scenes_figure(scenes: Sequence[Scene], titles: Sequence[str], ncols: int) -> Figure:
    if len(scenes) != len(titles):
        raise ValueError(f"{len(scenes)} scenes but {len(titles)} titles")
    return grid_figure(list(zip(scenes, titles)), ncols)


def plot_scenes(scenes: list[Scene], titles: list[str], path: str | Path, ncols: int) -> Path:
    """Draw `scenes` (one panel each, titled `titles`) `ncols` per row and write them to `path` as PNG."""
    return save_figure(scenes_figure(scenes, titles, ncols), path, dpi=DPI)


# ------------------------------------------------------------------------------------------------- gallery
def pick_scenes(meta: pd.DataFrame, per_cell: int, seed: int) -> dict[tuple[str, str], pd.DataFrame]:
    """(city, stratum) -> the metadata rows picked for that cell (at most `per_cell`), for every city of `meta`
    and every stratum; `default_rng(seed).choice` over the cell's sorted (seq_id, split) keys."""
    if per_cell < 1:
        raise ValueError(f"per_cell must be at least 1, got {per_cell}")
    picks: dict[tuple[str, str], pd.DataFrame] = {}
    for city in sorted(meta["city"].astype(str).unique()):
        for stratum in STRATA:
            cell = meta[(meta["city"].astype(str) == city) & (meta["stratum"] == stratum)]
            cell = cell.assign(seq_id=cell["seq_id"].astype(str), split=cell["split"].astype(str))
            cell = cell.sort_values(["seq_id", "split"], kind="stable").reset_index(drop=True)
            if len(cell) > per_cell:
                rows = np.random.default_rng(seed).choice(len(cell), size=per_cell, replace=False)
                cell = cell.iloc[rows].reset_index(drop=True)
            picks[(city, stratum)] = cell
    return picks


def gallery_slots(picks: dict[tuple[str, str], pd.DataFrame], per_cell: int, read) -> list[Slot]:
    """Row-major slots (a row per city, `per_cell` columns per stratum); `read(seq_id, split)` gives a Scene."""
    slots: list[Slot] = []
    for (city, stratum), rows in picks.items():
        for row in rows.itertuples(index=False):
            scene = read(row.seq_id, row.split)
            slots.append((scene, scene_title(city, stratum, row.seq_id, float(row.kappa), row.split)))
        slots += [
            f"no {stratum} scene\nin {city}" if i == len(rows) else "" for i in range(len(rows), per_cell)
        ]
    return slots


def gallery(data: str, out: str | Path, per_cell: int = 2, seed: int = 0) -> Path:
    """Write the gallery of `data` ("synthetic:<preset>" or an Argoverse-format root) to `out` (PNG)."""
    from fltp_flower.corpus import metadata, open_corpus
    from fltp_flower.data.dataset import read_scene

    try:
        corpus = open_corpus(data)
    except DataError:
        raise
    except ValueError as exc:  # an unknown synthetic preset
        raise DataError(data, str(exc)) from None
    meta = metadata(corpus)
    map_dir = None if corpus.map_dir is None else str(corpus.map_dir)
    picks = pick_scenes(meta, per_cell, seed)
    slots = gallery_slots(
        picks, per_cell, lambda seq_id, split: read_scene(corpus.scene_path(seq_id, split), map_dir)
    )
    return save_figure(grid_figure(slots, ncols=len(STRATA) * per_cell, group=per_cell), out, dpi=DPI)
