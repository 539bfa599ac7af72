"""Argoverse 2 motion-forecasting scenarios (parquet + log-map JSON), read with pandas/pyarrow and json only.

Resampling to the v1 horizon: an AV2 scenario has 110 steps at 10 Hz (timesteps 0..49 observed, 50..109
future). We keep timesteps `AV2_WINDOW` = 30..79: the 20 observed steps ending at AV2's last observed step
(timestep 49 -> scene step 19) and the 30 steps after it, so the focal agent's observation/future split is
exactly v1's (20 + 30 at 10 Hz). Tracks with no valid step in the window are dropped; tracks are ordered by
first appearance in the window (earliest timestep first, file order within a timestep). The focal track
(`focal_track_id`, object_category 3) becomes "AGENT", the track "AV" becomes "AV", the rest "OTHERS".
Timestamps are `start_timestamp` (ns) + timestep * 0.1 s, in seconds.

Map conversion (`read_av2_map_json`): AV2 lane segments carry neither a turn direction nor a traffic-control
flag. `turn_direction` is derived from the centerline's signed heading change (sum of the wrapped heading
differences of successive non-degenerate segments; x east, y north, counter-clockwise positive):
> +30 deg LEFT, < -30 deg RIGHT, otherwise NONE. `has_traffic_control` is always False. All lane types
(VEHICLE, BIKE, BUS) are kept, in file order; centerlines keep x, y (z dropped). Sensor-log archives have
no `centerline`: it is then the midpoint of the left and right lane boundaries, each resampled to
`MIDLINE_POINTS` = 10 points equally spaced by arc length (as the av2 map API derives it).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from fltp_flower.data.argoverse_v1 import VectorMap, lane_map_from_rows
from fltp_flower.data.errors import DataError
from fltp_flower.data.plausibility import check_plausible_tracks
from fltp_flower.data.scene import NO_LANE, NUM_STEPS, LaneMap, Scene

AV2_WINDOW = (30, 80)  # [first, stop) AV2 timesteps kept; timestep 49 (last observed) -> scene step 19
AV2_STEP_SECONDS = 0.1
TURN_THRESHOLD_DEG = 30.0
MIDLINE_POINTS = 10
_SCENARIO_COLUMNS = ("track_id", "object_category", "timestep", "position_x", "position_y",
                     "scenario_id", "start_timestamp", "focal_track_id", "city")


def heading_change_deg(centerline: np.ndarray) -> float:
    """Signed total heading change (degrees, CCW positive) along a (P, 2) polyline."""
    steps = np.diff(np.asarray(centerline, np.float64), axis=0)
    steps = steps[np.hypot(steps[:, 0], steps[:, 1]) > 1e-9]
    if steps.shape[0] < 2:
        return 0.0
    headings = np.arctan2(steps[:, 1], steps[:, 0])
    turns = (np.diff(headings) + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(turns.sum()))


def turn_direction_code(centerline: np.ndarray) -> int:
    """0 NONE / 1 LEFT / 2 RIGHT from `heading_change_deg` against +-`TURN_THRESHOLD_DEG`."""
    change = heading_change_deg(centerline)
    return 1 if change > TURN_THRESHOLD_DEG else 2 if change < -TURN_THRESHOLD_DEG else 0


def resample_polyline(line: np.ndarray, num_points: int) -> np.ndarray:
    """(num_points, 2) points equally spaced by arc length along the (P, 2) polyline `line`."""
    seg = np.hypot(*np.diff(line, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] <= 0.0:
        return np.repeat(line[:1], num_points, axis=0)
    target = np.linspace(0.0, arc[-1], num_points)
    return np.stack([np.interp(target, arc, line[:, 0]), np.interp(target, arc, line[:, 1])], axis=1)


def _points(path: Path, lane: str, what: str, points: object) -> np.ndarray:
    try:
        line = np.array([[float(p["x"]), float(p["y"])] for p in points], np.float64).reshape(-1, 2)  # type: ignore
    except (TypeError, KeyError, ValueError):
        raise DataError(path, f"lane {lane}: {what} is not a list of {{x, y}} points") from None
    if line.shape[0] < 2 or not np.isfinite(line).all():
        raise DataError(path, f"lane {lane}: {what} has {line.shape[0]} point(s) (needs >= 2) or non-finite values")
    return line


def _lane_id(path: Path, lane: str, what: str, value: object) -> int:
    if value is None:
        return NO_LANE
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise DataError(path, f"lane {lane}: {what} {value!r} is not a lane id")
    try:
        return int(value)
    except ValueError:
        raise DataError(path, f"lane {lane}: {what} {value!r} is not a lane id") from None


def _lane_row(path: Path, key: str, seg: object) -> tuple:
    if not isinstance(seg, dict):
        raise DataError(path, f"lane segment {key} is not an object")
    for name in ("id", "is_intersection", "predecessors", "successors"):
        if name not in seg:
            raise DataError(path, f"lane segment {key}: missing key {name!r}")
    lane = str(seg["id"])
    if "centerline" in seg:
        line = _points(path, lane, "centerline", seg["centerline"])
    elif "left_lane_boundary" in seg and "right_lane_boundary" in seg:
        left = _points(path, lane, "left_lane_boundary", seg["left_lane_boundary"])
        right = _points(path, lane, "right_lane_boundary", seg["right_lane_boundary"])
        line = 0.5 * (resample_polyline(left, MIDLINE_POINTS) + resample_polyline(right, MIDLINE_POINTS))
    else:
        raise DataError(path, f"lane {lane}: neither a centerline nor left/right lane boundaries")
    if not isinstance(seg["is_intersection"], bool):
        raise DataError(path, f"lane {lane}: is_intersection {seg['is_intersection']!r} is not a boolean")
    links = []
    for name in ("predecessors", "successors"):
        if not isinstance(seg[name], list):
            raise DataError(path, f"lane {lane}: {name} is not a list")
        links.append(tuple(_lane_id(path, lane, name, v) for v in seg[name]))
    return (_lane_id(path, lane, "id", seg["id"]), line, seg["is_intersection"], turn_direction_code(line), False,
            _lane_id(path, lane, "left_neighbor_id", seg.get("left_neighbor_id")),
            _lane_id(path, lane, "right_neighbor_id", seg.get("right_neighbor_id")), links[0], links[1])


def read_av2_map_json(path: str | Path) -> LaneMap:
    """The lane segments of an AV2 `log_map_archive_*.json` as a LaneMap (see the module docstring)."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as handle:
            archive = json.load(handle)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(path, f"not valid JSON: {exc}") from None
    except OSError as exc:
        raise DataError(path, f"cannot read file: {exc}") from None
    if not isinstance(archive, dict) or not isinstance(archive.get("lane_segments"), dict):
        raise DataError(path, "no 'lane_segments' object (not an AV2 log map archive)")
    return lane_map_from_rows([_lane_row(path, k, v) for k, v in archive["lane_segments"].items()])


def _one_file(folder: Path, pattern: str) -> Path:
    found = sorted(folder.glob(pattern))
    if len(found) != 1:
        raise DataError(folder, f"expected exactly one {pattern}, found {len(found)}")
    return found[0]


def _read_tracks(path: Path) -> pd.DataFrame:
    try:
        frame = pd.read_parquet(path, columns=list(_SCENARIO_COLUMNS))
    except (OSError, ValueError, KeyError) as exc:  # pyarrow errors subclass these
        if isinstance(exc, FileNotFoundError):
            raise DataError(path, "file not found") from None
        try:
            names = set(pd.read_parquet(path).columns)
        except Exception:  # noqa: BLE001 - any failure here means the file is not a readable parquet
            raise DataError(path, f"not a readable parquet file: {exc}") from None
        missing = [c for c in _SCENARIO_COLUMNS if c not in names]
        raise DataError(path, f"missing column(s) {', '.join(missing)}" if missing else str(exc)) from None
    if len(frame) == 0:
        raise DataError(path, "no rows")
    return frame


def read_av2_scenario(scenario_dir: str | Path, lane_margin: float | None = None) -> Scene:
    """Read `scenario_<id>.parquet` + `log_map_archive_<id>.json` of one AV2 scenario folder into a Scene.

    `lane_margin=None` keeps every lane of the (already scenario-local) map archive; a number keeps the lanes
    whose buffered bbox overlaps the bbox of all valid positions expanded by that many metres. Physically
    implausible tracks in the window (`fltp_flower.data.plausibility`) are bad input.
    """
    folder = Path(scenario_dir)
    if not folder.is_dir():
        raise DataError(folder, "not a scenario folder")
    parquet = _one_file(folder, "scenario_*.parquet")
    lanes = read_av2_map_json(_one_file(folder, "log_map_archive_*.json"))
    frame = _read_tracks(parquet)
    steps = frame["timestep"].to_numpy(np.int64)
    xy = np.stack([frame["position_x"].to_numpy(np.float64), frame["position_y"].to_numpy(np.float64)], axis=1)
    if not np.isfinite(xy).all():
        raise DataError(parquet, "non-finite position_x/position_y")
    duplicated = frame.duplicated(["track_id", "timestep"]).to_numpy()
    if duplicated.any():
        row = int(np.flatnonzero(duplicated)[0])
        raise DataError(parquet, f"duplicate (track_id, timestep) rows, e.g. track {frame['track_id'].iloc[row]} "
                                 f"at timestep {steps[row]}")
    focal_id = str(frame["focal_track_id"].iloc[0])
    in_window = (steps >= AV2_WINDOW[0]) & (steps < AV2_WINDOW[1])
    order = np.flatnonzero(in_window)[np.argsort(steps[in_window], kind="stable")]
    track_codes, track_ids = pd.factorize(frame["track_id"].to_numpy(object)[order].astype(str), sort=False)
    track_ids = np.asarray(track_ids, dtype=str)
    cell = track_codes.astype(np.int64) * NUM_STEPS + (steps[order] - AV2_WINDOW[0])
    counts = np.bincount(cell, minlength=len(track_ids) * NUM_STEPS)
    agents = np.flatnonzero(track_ids == focal_id)
    avs = np.flatnonzero(track_ids == "AV")
    if agents.size != 1:
        raise DataError(parquet, f"focal track {focal_id} has no step in timesteps {AV2_WINDOW[0]}..{AV2_WINDOW[1] - 1}")
    if avs.size != 1:
        raise DataError(parquet, f"no AV track with a step in timesteps {AV2_WINDOW[0]}..{AV2_WINDOW[1] - 1}")
    object_types = np.full(len(track_ids), "OTHERS", dtype="<U6")
    object_types[agents[0]], object_types[avs[0]] = "AGENT", "AV"
    positions = np.zeros((len(track_ids) * NUM_STEPS, 2), np.float64)
    positions[cell] = xy[order]
    start = float(frame["start_timestamp"].iloc[0]) / 1e9
    scene = Scene(
        seq_id=str(frame["scenario_id"].iloc[0]),
        city=str(frame["city"].iloc[0]),
        timestamps=start + AV2_STEP_SECONDS * np.arange(*AV2_WINDOW, dtype=np.float64),
        track_ids=track_ids,
        object_types=object_types,
        positions=positions.reshape(-1, NUM_STEPS, 2),
        valid=(counts > 0).reshape(-1, NUM_STEPS),
        agent_index=int(agents[0]),
        av_index=int(avs[0]),
        lanes=lanes,
        source=str(parquet),
    )
    check_plausible_tracks(parquet, scene, first_timestep=AV2_WINDOW[0])
    if lane_margin is None:
        return scene
    rows = VectorMap(city=scene.city, lanes=lanes).lanes_near(xy[order], lane_margin)
    return replace(scene, lanes=lanes.subset(rows))
