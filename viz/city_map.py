"""Map of a built-in synthetic city: lanes coloured by road class, connectors, kerb parking slots, crosswalks
and sidewalks (`python -m viz.city_map [out.png]` draws both cities side by side)."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from viz._style import plt, save_figure

CLASS_COLOURS = {
    "arterial": "#c0392b",
    "collector": "#e67e22",
    "residential": "#27ae60",
    "ramp": "#8e44ad",
    "ring": "#2980b9",
    "connector": "#9a9a9a",
}
CAR = (4.5, 1.9)  # m, the footprint drawn for a kerb slot


def _draw(ax, city: str, bbox: tuple[float, float, float, float] | None = None) -> None:
    from fltp_flower.data.synthetic.cities import city_layout, city_network

    net, layout = city_network(city), city_layout(city)
    lines = net.points
    for cls, colour in CLASS_COLOURS.items():
        rows = np.flatnonzero(layout.lane_class == cls)
        if rows.shape[0] == 0:
            continue
        width = 0.5 if cls == "connector" else 1.0
        ax.add_collection(
            LineCollection(
                list(lines[rows]), colors=colour, linewidths=width, zorder=2 if cls != "connector" else 1
            )
        )
    # direction arrows on a sample of road lanes
    road_rows = np.flatnonzero(layout.lane_class != "connector")[::7]
    mid = lines[road_rows, SIM_MID]
    d = lines[road_rows, SIM_MID + 1] - lines[road_rows, SIM_MID - 1]
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    ax.quiver(mid[:, 0], mid[:, 1], d[:, 0], d[:, 1], color="#555555", scale=60, width=0.0015, zorder=3)
    if net.kerb_slots.shape[0]:
        cars = []
        for x, y, h in net.kerb_slots:
            c, s = np.cos(h), np.sin(h)
            corner = np.array([x, y]) - 0.5 * CAR[0] * np.array([c, s]) + 0.5 * CAR[1] * np.array([s, -c])
            cars.append(Rectangle(corner, CAR[0], CAR[1], angle=float(np.rad2deg(h))))
        ax.add_collection(PatchCollection(cars, facecolor="#34495e", edgecolor="none", alpha=0.55, zorder=2))
    if net.sidewalks.shape[0]:
        ax.add_collection(LineCollection(list(net.sidewalks), colors="#b08d57", linewidths=0.6, zorder=1))
    if net.crosswalks.shape[0]:
        ax.add_collection(LineCollection(list(net.crosswalks), colors="#111111", linewidths=2.2, zorder=4))
        ax.add_collection(
            LineCollection(
                list(net.crosswalks), colors="#ffffff", linewidths=1.2, linestyles=(0, (1, 1)), zorder=5
            )
        )
    kinds = layout.node_kind
    marks = {
        "signal": ("o", "#e74c3c"),
        "stop": ("s", "#c0392b"),
        "allstop": ("s", "#7b241c"),
        "yield": ("v", "#f1c40f"),
        "free": ("o", "#bbbbbb"),
        "culdesac": ("D", "#16a085"),
    }
    for kind, (marker, colour) in marks.items():
        xy = layout.node_xy[kinds == kind]
        if xy.shape[0]:
            ax.scatter(xy[:, 0], xy[:, 1], s=9, marker=marker, color=colour, zorder=6, linewidths=0)
    yielded = np.flatnonzero(net.yield_controlled)
    if yielded.shape[0]:
        ax.scatter(lines[yielded, 0, 0], lines[yielded, 0, 1], s=6, marker="^", color="#f39c12", zorder=6)
    u_turns = np.flatnonzero(layout.lane_loop)
    for row in u_turns:
        ax.plot(lines[row, :, 0], lines[row, :, 1], color="#e84393", linewidth=0.8, zorder=3)
    lo, hi = lines.reshape(-1, 2).min(0), lines.reshape(-1, 2).max(0)
    if bbox is None:
        ax.set_xlim(lo[0] - 20, hi[0] + 20)
        ax.set_ylim(lo[1] - 20, hi[1] + 20)
    else:
        ax.set_xlim(bbox[0], bbox[2])
        ax.set_ylim(bbox[1], bbox[3])
    ax.set_aspect("equal")
    km = float(net.length.sum()) / 1000.0
    ax.set_title(
        f"{city}: {net.num_lanes} lanes ({int(net.lanes.is_intersection.sum())} in junctions), {km:.1f} lane-km, "
        f"{net.kerb_slots.shape[0]} kerb slots, {net.crosswalks.shape[0]} crosswalks, "
        f"{net.sidewalks.shape[0]} sidewalk segments",
        fontsize=8,
    )
    ax.tick_params(labelsize=6)


SIM_MID = 16


def plot_city(
    city: str | Sequence[str],
    path: str | Path,
    bbox: tuple[float, float, float, float] | None = None,
    size: float = 11.0,
) -> Path:
    """Draw one city (or several side by side) to the PNG `path`; `bbox` = (x0, y0, x1, y1) zooms in."""
    from fltp_flower.data.synthetic.cities import city_network

    cities = [city] if isinstance(city, str) else list(city)
    ratios = []
    for name in cities:
        if bbox is None:
            pts = city_network(name).points.reshape(-1, 2)
            (x0, y0), (x1, y1) = pts.min(0) - 20, pts.max(0) + 20
        else:
            x0, y0, x1, y1 = bbox
        ratios.append((x1 - x0) / (y1 - y0))
    fig, axes = plt.subplots(
        1,
        len(cities),
        figsize=(size * sum(ratios), size),
        squeeze=False,
        gridspec_kw={"width_ratios": ratios},
    )
    for ax, name in zip(axes[0], cities):
        _draw(ax, name, bbox)
    handles = [Line2D([], [], color=c, label=k) for k, c in CLASS_COLOURS.items()]
    handles += [
        Line2D([], [], color="#b08d57", label="sidewalk"),
        Line2D([], [], color="#111111", linewidth=2.2, label="crosswalk"),
        Line2D([], [], color="#34495e", marker="s", linestyle="", label="kerb slot"),
        Line2D([], [], color="#e84393", label="U-turn"),
    ]
    axes[0][0].legend(handles=handles, fontsize=7, loc="upper left")
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


if __name__ == "__main__":
    plot_city(("URBAN", "SUBURB"), sys.argv[1] if len(sys.argv) > 1 else "/tmp/city-maps.png")
