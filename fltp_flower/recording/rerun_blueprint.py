"""Entity paths, colours and the default blueprint of a run's `.rrd` (see docs/recording.md).

Coordinates in the file are the scene views' (y-up) with y negated, because Rerun's Spatial2DView is y-down.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import numpy as np
import rerun.blueprint as rrb

# Distinct, saturated mode colours (RGB); the viewer screenshot test looks for them.
MODE_COLORS = np.array(
    [
        [230, 25, 75],
        [60, 180, 75],
        [245, 130, 48],
        [0, 130, 200],
        [145, 30, 180],
        [240, 50, 230],
        [170, 110, 40],
        [128, 128, 0],
        [250, 190, 212],
        [0, 128, 128],
    ],
    dtype=np.uint8,
)
LANE_COLOR = (95, 95, 100)
AGENT_COLOR = (120, 150, 200)
HISTORY_COLOR = (255, 255, 255)
GT_COLOR = (0, 230, 230)
BACKGROUND = (22, 22, 28)

DISPLACEMENT = ("minADE", "minFDE")
RATES = ("MR",)
LIKELIHOOD = ("NLL", "brierMinFDE")
SELECTION_TEXT = "/selection/text"
SELECTION_COUNTS = "/selection/count"


def selection_markdown(round: int, rules: Mapping[int, str]) -> str:
    """The text logged at SELECTION_TEXT: a round's selection {client id: rule} as a markdown table."""
    rows = "".join(f"| {c} | {r} |\n" for c, r in sorted(rules.items()))
    return f"**round {round}**: {len(rules)} client(s) selected\n\n| client | rule |\n|---|---|\n{rows}"


def mode_colors(k: int) -> np.ndarray:
    """(k, 3) uint8 colours, cycling the palette when k exceeds it."""
    return MODE_COLORS[np.arange(k) % len(MODE_COLORS)]


def flip(points: np.ndarray) -> np.ndarray:
    """y-up (..., 2) -> Rerun's y-down 2D view (a copy, float32)."""
    out = np.array(points, dtype=np.float32, copy=True)
    out[..., 1] *= -1.0
    return out


def safe_name(text: str) -> str:
    """An entity-path part: characters other than letters, digits, '_' and '-' become '_'."""
    return re.sub(r"[^A-Za-z0-9_\-]", "_", str(text)) or "_"


def scene_path(seq_id: str) -> str:
    return f"/scenes/{safe_name(seq_id)}"


def metric_path(name: str) -> str:
    """ "minADE" -> /metrics/val/minADE; per stratum "minADE/E" -> /metrics/val/E/minADE."""
    metric, _, stratum = str(name).partition("/")
    return (
        f"/metrics/val/{safe_name(stratum)}/{safe_name(metric)}"
        if stratum
        else f"/metrics/val/{safe_name(metric)}"
    )


def scene_bounds(view: dict, margin: float = 8.0) -> rrb.VisualBounds2D:
    """Visual bounds (flipped frame) around the target's history and future, with a margin in metres."""
    pts = np.concatenate(
        [
            np.asarray(view["target_history"]).reshape(-1, 2),
            np.asarray(view["target_future"]).reshape(-1, 2),
            np.asarray(view["target_origin"]).reshape(1, 2),
        ]
    )
    flipped = flip(pts)
    lo, hi = flipped.min(0) - margin, flipped.max(0) + margin
    half = max(hi[0] - lo[0], (hi[1] - lo[1]) * 16 / 9) / 2  # keep a landscape aspect
    cx, cy = (lo + hi) / 2
    return rrb.VisualBounds2D(
        x_range=[float(cx - half), float(cx + half)],
        y_range=[float(cy - half * 9 / 16), float(cy + half * 9 / 16)],
    )


def default_blueprint(views: Sequence[dict]) -> rrb.Blueprint:
    """A tab per scene (2D, y-down), metric / selection time series and the round's selection beside, time
    panel on `round`."""
    tabs = [
        rrb.Spatial2DView(
            name=f"{v['stratum']} · {v['seq_id']}",
            origin=scene_path(v["seq_id"]),
            visual_bounds=scene_bounds(v),
            background=BACKGROUND,
        )
        for v in views
    ]
    overall = [metric_path(m) for m in DISPLACEMENT]
    side = rrb.Vertical(
        rrb.TimeSeriesView(name="val minADE / minFDE", origin="/metrics/val", contents=overall),
        rrb.TimeSeriesView(name="val MR", origin="/metrics/val", contents=[metric_path(m) for m in RATES]),
        rrb.TimeSeriesView(
            name="val NLL / brier-minFDE",
            origin="/metrics/val",
            contents=[metric_path(m) for m in LIKELIHOOD],
        ),
        rrb.TimeSeriesView(name="clients selected per rule", origin=SELECTION_COUNTS),
        rrb.TextDocumentView(name="selection", origin=SELECTION_TEXT),
        row_shares=[3, 2, 2, 2, 2],
    )
    main = rrb.Tabs(*tabs) if tabs else rrb.Spatial2DView(name="scenes", origin="/scenes")
    return rrb.Blueprint(
        rrb.Horizontal(main, side, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="round", state="collapsed"),
    )
