"""Argoverse Motion Forecasting v1.1: sequence CSVs, the vector-map XML and the dataset layout.

A sequence CSV has columns TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME, 50 unique timestamps, exactly one
AGENT and one AV track. A dataset root is `<root>/<split>/data/*.csv` with maps in `<root>/map_files/`
(`pruned_argoverse_{CITY}_{ID}_vector_map.xml`). Every bad input raises `DataError(path, problem)`.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from fltp_flower.data.errors import DataError
from fltp_flower.data.files import atomic_write_text
from fltp_flower.data.plausibility import check_plausible_tracks
from fltp_flower.data.scene import NO_LANE, NUM_STEPS, TURN_DIRECTIONS, LaneMap, Scene

CSV_COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
OBJECT_TYPES = ("AGENT", "AV", "OTHERS")
HALLUCINATED_LANE_HALF_WIDTH = 1.9  # metres; Argoverse's halluc bbox table buffers centerlines by this
CITY_IDS = {"MIA": 10316, "PIT": 10314}
_CSV_DTYPES = {"TIMESTAMP": np.float64, "TRACK_ID": object, "OBJECT_TYPE": object,
               "X": np.float64, "Y": np.float64, "CITY_NAME": object}
_MAP_NAME = re.compile(r"pruned_argoverse_([A-Za-z]+)_(\d+)_vector_map\.xml$")


# ----------------------------------------------------------------------------------------- sequence CSV
def _diagnose_csv(path: Path) -> None:
    """Re-read a CSV that failed the fast path as text and raise the DataError that names the problem."""
    try:
        frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    except pd.errors.EmptyDataError:
        raise DataError(path, "empty file (no header, no rows)") from None
    except (pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise DataError(path, f"not a readable CSV: {exc}") from None
    _check_columns(path, frame)
    for column in ("TIMESTAMP", "X", "Y"):
        numbers = pd.to_numeric(frame[column], errors="coerce").to_numpy(np.float64)
        _check_finite(path, column, numbers, frame[column].to_numpy())
    raise DataError(path, "could not parse the CSV")


def _check_columns(path: Path, frame: pd.DataFrame) -> None:
    missing = [c for c in CSV_COLUMNS if c not in frame.columns]
    if missing:
        raise DataError(path, f"missing column(s) {', '.join(missing)} (header: {', '.join(frame.columns)})")


def _check_finite(path: Path, column: str, numbers: np.ndarray, raw: np.ndarray | None = None) -> None:
    bad = np.flatnonzero(~np.isfinite(numbers))
    if bad.size:
        row = int(bad[0])
        value = "" if raw is None else f" {str(raw[row])!r}"
        raise DataError(path, f"column {column} has a non-numeric value{value} at data row {row + 1} "
                              f"(line {row + 2}); {bad.size} bad row(s) in all")


def _first_index(codes: np.ndarray, count: int) -> np.ndarray:
    """(count,) index of the first row holding each code in 0..count-1."""
    first = np.full(count, codes.shape[0], np.int64)
    np.minimum.at(first, codes, np.arange(codes.shape[0]))
    return first


def read_sequence_csv(path: str | Path, vector_map: VectorMap | Mapping[str, VectorMap] | None = None,
                      lane_margin: float = 100.0) -> Scene:
    """Read one Argoverse v1.1 forecasting CSV into a Scene (N tracks in order of first appearance, T=50).

    Physically implausible tracks (`fltp_flower.data.plausibility`) are bad input.

    With `vector_map` (one city's map, or a city -> map mapping), `scene.lanes` holds the map lanes (map order)
    whose buffered centerline bbox overlaps the bbox of all valid positions expanded by `lane_margin` metres.
    """
    path = Path(path)
    try:
        frame = pd.read_csv(path, dtype=_CSV_DTYPES, keep_default_na=False)
    except (ValueError, pd.errors.ParserError, UnicodeDecodeError):
        _diagnose_csv(path)
        raise  # unreachable: _diagnose_csv always raises
    except OSError as exc:
        raise DataError(path, f"cannot read file: {exc}") from None
    _check_columns(path, frame)
    if len(frame) == 0:
        raise DataError(path, "empty file (header only, no rows)")
    for column in ("TRACK_ID", "OBJECT_TYPE", "CITY_NAME"):
        empty = np.flatnonzero(frame[column].to_numpy() == "")
        if empty.size:
            raise DataError(path, f"column {column} is empty at data row {empty[0] + 1} (line {empty[0] + 2})")
    stamps = frame["TIMESTAMP"].to_numpy(np.float64)
    xy = np.stack([frame["X"].to_numpy(np.float64), frame["Y"].to_numpy(np.float64)], axis=1)
    _check_finite(path, "TIMESTAMP", stamps)
    _check_finite(path, "X", xy[:, 0])
    _check_finite(path, "Y", xy[:, 1])

    cities = pd.unique(frame["CITY_NAME"].to_numpy())
    if len(cities) != 1:
        raise DataError(path, f"more than one CITY_NAME: {sorted(map(str, cities))}")
    timestamps, step = np.unique(stamps, return_inverse=True)
    if timestamps.shape[0] != NUM_STEPS:
        raise DataError(path, f"{timestamps.shape[0]} unique timestamps, expected {NUM_STEPS}")
    track_codes, track_ids = pd.factorize(frame["TRACK_ID"].to_numpy(), sort=False)
    num_tracks = len(track_ids)
    cell = track_codes.astype(np.int64) * NUM_STEPS + step
    counts = np.bincount(cell, minlength=num_tracks * NUM_STEPS)
    if counts.max() > 1:
        order = np.argsort(cell, kind="stable")
        row = int(order[1:][cell[order][1:] == cell[order][:-1]].min())
        raise DataError(path, f"duplicate (TRACK_ID, TIMESTAMP) rows, e.g. track {track_ids[track_codes[row]]} "
                              f"at {float(stamps[row])!r} (line {row + 2})")

    row_types = frame["OBJECT_TYPE"].to_numpy()
    track_types = row_types[_first_index(track_codes, num_tracks)]
    mixed = np.flatnonzero(track_types[track_codes] != row_types)
    if mixed.size:
        raise DataError(path, f"track {track_ids[track_codes[mixed[0]]]} has more than one OBJECT_TYPE")
    unknown = sorted(set(map(str, track_types)) - set(OBJECT_TYPES))
    if unknown:
        raise DataError(path, f"unknown OBJECT_TYPE(s) {unknown}; expected one of {list(OBJECT_TYPES)}")
    agents = np.flatnonzero(track_types == "AGENT")
    avs = np.flatnonzero(track_types == "AV")
    if agents.size != 1:
        raise DataError(path, "no AGENT track" if agents.size == 0 else f"{agents.size} AGENT tracks, expected 1")
    if avs.size != 1:
        raise DataError(path, "no AV track" if avs.size == 0 else f"{avs.size} AV tracks, expected 1")

    positions = np.zeros((num_tracks * NUM_STEPS, 2), np.float64)
    positions[cell] = xy
    scene = Scene(
        seq_id=path.stem,
        city=str(cities[0]),
        timestamps=timestamps,
        track_ids=np.asarray(track_ids, dtype=str),
        object_types=track_types.astype(str),
        positions=positions.reshape(num_tracks, NUM_STEPS, 2),
        valid=(counts > 0).reshape(num_tracks, NUM_STEPS),
        agent_index=int(agents[0]),
        av_index=int(avs[0]),
        source=str(path),
    )
    check_plausible_tracks(path, scene)
    if vector_map is None:
        return scene
    if isinstance(vector_map, Mapping):
        if scene.city not in vector_map:
            raise DataError(path, f"no vector map for city {scene.city} (have {sorted(vector_map)})")
        vector_map = vector_map[scene.city]
    if vector_map.city != scene.city:
        raise DataError(path, f"CSV city {scene.city} does not match the map's city {vector_map.city}")
    rows = vector_map.lanes_near(xy, lane_margin)
    return replace(scene, lanes=vector_map.lanes.subset(rows))


def write_sequence_csv(path: str | Path, scene: Scene, atomic: bool = True) -> None:
    """Write the valid entries of `scene` in the Argoverse layout (rows by timestamp, then track order).

    Floats are written with `repr` (shortest exact round trip), so read(write(scene)) reproduces the arrays.
    `atomic=False` writes in place: only for bulk writers whose whole output counts as written once a marker
    file of their own is (the synthetic city's `synthetic.json`).
    """
    names = [*scene.track_ids.tolist(), *scene.object_types.tolist(), scene.city]
    if any(("," in name or "\n" in name or name == "") for name in names):
        raise ValueError(f"scene {scene.seq_id}: track ids, object types and city must be non-empty, comma-free")
    steps, tracks = np.nonzero(scene.valid.T)
    xy = scene.positions[tracks, steps]
    stamp_text = [repr(float(t)) for t in scene.timestamps]
    track_text = [f"{tid},{kind}" for tid, kind in zip(scene.track_ids.tolist(), scene.object_types.tolist())]
    city = scene.city
    body = "".join([f"{stamp_text[t]},{track_text[n]},{x!r},{y!r},{city}\n"
                    for t, n, x, y in zip(steps.tolist(), tracks.tolist(), xy[:, 0].tolist(), xy[:, 1].tolist())])
    text = ",".join(CSV_COLUMNS) + "\n" + body
    if atomic:
        atomic_write_text(path, text)
    else:
        Path(path).write_bytes(text.encode("utf-8"))


# --------------------------------------------------------------------------------------------- vector map
@dataclass(frozen=True, eq=False)
class VectorMap:
    """The lanes of one city with spatial lookups (bbox table + KD-tree over all centerline points)."""

    city: str
    lanes: LaneMap
    source: str = ""
    _bboxes: np.ndarray = field(init=False, repr=False, compare=False)  # (L, 4) xmin, ymin, xmax, ymax
    _point_lane: np.ndarray = field(init=False, repr=False, compare=False)  # (sum P_l,) lane row per point
    _tree: cKDTree = field(init=False, repr=False, compare=False)
    _rows: dict[int, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lines = self.lanes.centerlines
        points = np.concatenate(lines) if lines else np.zeros((0, 2))
        lengths = np.array([len(c) for c in lines], np.int64)
        buffer = HALLUCINATED_LANE_HALF_WIDTH
        bboxes = np.array([[*(c.min(0) - buffer), *(c.max(0) + buffer)] for c in lines]).reshape(-1, 4)
        object.__setattr__(self, "_bboxes", bboxes)
        object.__setattr__(self, "_point_lane", np.repeat(np.arange(len(lines)), lengths))
        object.__setattr__(self, "_tree", cKDTree(points))
        object.__setattr__(self, "_rows", {int(i): r for r, i in enumerate(self.lanes.lane_ids.tolist())})

    def row_of(self, lane_id: int) -> int:
        """Row of `lane_id` in `self.lanes`; KeyError if the map has no such lane."""
        try:
            return self._rows[int(lane_id)]
        except KeyError:
            raise KeyError(f"lane {lane_id} not in the {self.city} map ({self.source})") from None

    def lanes_in_bbox(self, xmin: float, ymin: float, xmax: float, ymax: float) -> np.ndarray:
        """(L',) ascending rows of lanes whose 1.9 m-buffered centerline bbox overlaps the query box."""
        b = self._bboxes
        hit = (b[:, 0] <= xmax) & (b[:, 2] >= xmin) & (b[:, 1] <= ymax) & (b[:, 3] >= ymin)
        return np.flatnonzero(hit)

    def lanes_within(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """(L',) ascending rows of lanes with a centerline point within `radius` of any query point (M, 2)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        if xy.shape[0] == 0 or self._point_lane.shape[0] == 0:
            return np.zeros(0, np.int64)
        hits = self._tree.query_ball_point(xy, radius, return_sorted=False)
        flat = np.fromiter((i for hit in hits for i in hit), np.int64)
        return np.unique(self._point_lane[flat])

    def lanes_near(self, xy: np.ndarray, margin: float) -> np.ndarray:
        """Rows of `lanes_in_bbox` for the bbox of the points `xy` (M, 2) expanded by `margin` metres."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        if xy.shape[0] == 0:
            return np.zeros(0, np.int64)
        (xmin, ymin), (xmax, ymax) = xy.min(0) - margin, xy.max(0) + margin
        return self.lanes_in_bbox(xmin, ymin, xmax, ymax)


def _bool_tag(path: Path, lane_id: int, key: str, value: str) -> bool:
    if value not in ("True", "False"):
        raise DataError(path, f"lane {lane_id}: tag {key} has bad boolean {value!r} (expected 'True'/'False')")
    return value == "True"


def _int_value(path: Path, what: str, value: str | None) -> int:
    try:
        return int(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DataError(path, f"{what}: {value!r} is not an integer") from None


def _parse_way(path: Path, way: ET.Element, nodes: dict[int, tuple[float, float]]) -> tuple:
    """One `way` element -> (lane_id, centerline (P,2), is_int, turn, traffic, left, right, preds, succs)."""
    if "lane_id" not in way.attrib:
        raise DataError(path, "way element without lane_id")
    lane_id = _int_value(path, "way lane_id", way.attrib["lane_id"])
    tags: dict[str, str] = {}
    links: dict[str, list[int]] = {"predecessor": [], "successor": []}
    refs: list[tuple[float, float]] = []
    for child in way:
        if child.tag == "nd":
            ref = _int_value(path, f"lane {lane_id} nd ref", child.get("ref"))
            if ref not in nodes:
                raise DataError(path, f"lane {lane_id}: nd ref {ref} to an unknown node")
            refs.append(nodes[ref])
        elif child.tag == "tag":
            key, value = child.get("k"), child.get("v")
            if key is None or value is None:
                raise DataError(path, f"lane {lane_id}: tag element without k or v")
            if key in links:
                links[key].append(_int_value(path, f"lane {lane_id} {key}", value))
            else:
                tags[key] = value
        else:
            raise DataError(path, f"lane {lane_id}: unknown element <{child.tag}> inside way")
    if len(refs) < 2:
        raise DataError(path, f"lane {lane_id} has {len(refs)} centerline point(s), needs >= 2")
    for key in ("has_traffic_control", "turn_direction", "is_intersection", "l_neighbor_id", "r_neighbor_id"):
        if key not in tags:
            raise DataError(path, f"lane {lane_id}: missing tag {key}")
    if tags["turn_direction"] not in TURN_DIRECTIONS:
        raise DataError(path, f"lane {lane_id}: bad turn_direction {tags['turn_direction']!r} "
                              f"(expected one of {list(TURN_DIRECTIONS)})")
    neighbours = [NO_LANE if tags[k] == "None" else _int_value(path, f"lane {lane_id} {k}", tags[k])
                  for k in ("l_neighbor_id", "r_neighbor_id")]
    return (lane_id, np.array(refs, np.float64),
            _bool_tag(path, lane_id, "is_intersection", tags["is_intersection"]),
            TURN_DIRECTIONS.index(tags["turn_direction"]),
            _bool_tag(path, lane_id, "has_traffic_control", tags["has_traffic_control"]),
            neighbours[0], neighbours[1], tuple(links["predecessor"]), tuple(links["successor"]))


def lane_map_from_rows(rows: list[tuple]) -> LaneMap:
    """Assemble a LaneMap from `_parse_way`-shaped tuples (also used by the AV2 reader)."""
    cols = list(zip(*rows)) if rows else [()] * 9
    return LaneMap(
        lane_ids=np.array(cols[0], np.int64), centerlines=tuple(cols[1]),
        is_intersection=np.array(cols[2], bool), turn_direction=np.array(cols[3], np.int8),
        has_traffic_control=np.array(cols[4], bool), left_neighbor=np.array(cols[5], np.int64),
        right_neighbor=np.array(cols[6], np.int64), predecessors=tuple(cols[7]), successors=tuple(cols[8]))


def _consume_map_events(path: Path, events, nodes: dict[int, tuple[float, float]], rows: list[tuple]) -> None:
    """Walk iterparse (start, end) events: root children must be node/way; ways resolve nd refs to nodes."""
    seen: set[int] = set()
    depth = 0
    root: ET.Element | None = None
    for event, elem in events:
        if event == "start":
            depth += 1
            if depth == 1:
                root = elem
            elif depth == 2 and elem.tag not in ("node", "way"):
                raise DataError(path, f"unknown element <{elem.tag}> (expected node or way)")
            continue
        depth -= 1
        if depth != 1:
            continue
        if elem.tag == "node":
            node_id = _int_value(path, "node id", elem.get("id"))
            if node_id in nodes:
                raise DataError(path, f"duplicate node id {node_id}")
            try:
                nodes[node_id] = (float(elem.attrib["x"]), float(elem.attrib["y"]))
            except (KeyError, ValueError):
                raise DataError(path, f"node {node_id}: missing or non-numeric x/y") from None
        else:
            row = _parse_way(path, elem, nodes)
            if row[0] in seen:
                raise DataError(path, f"duplicate lane_id {row[0]}")
            seen.add(row[0])
            rows.append(row)
        assert root is not None
        root.clear()  # keep memory flat on tens-of-MB files


def read_vector_map_xml(path: str | Path, city: str | None = None) -> VectorMap:
    """Read an Argoverse v1 `pruned_argoverse_{CITY}_{ID}_vector_map.xml` (streamed with iterparse).

    Centerlines keep x, y only (an optional node `height` is ignored). City from the file name unless given.
    """
    path = Path(path)
    if city is None:
        match = _MAP_NAME.search(path.name)
        if match is None:
            raise DataError(path, "cannot infer the city from the file name (expected "
                                  "pruned_argoverse_{CITY}_{ID}_vector_map.xml); pass city=")
        city = match.group(1)
    nodes: dict[int, tuple[float, float]] = {}
    rows: list[tuple] = []
    try:
        with open(path, "rb") as handle:
            _consume_map_events(path, ET.iterparse(handle, events=("start", "end")), nodes, rows)
    except ET.ParseError as exc:
        raise DataError(path, f"not XML or truncated: {exc}") from None
    except OSError as exc:
        raise DataError(path, f"cannot read file: {exc}") from None
    return VectorMap(city=city, lanes=lane_map_from_rows(rows), source=str(path))


def write_vector_map_xml(path: str | Path, lanes: LaneMap, city_id: int = 0) -> None:
    """Write `lanes` as an Argoverse v1 vector-map XML (nodes first, then ways), atomically."""
    parts = [f'<?xml version="1.0" encoding="utf-8"?>\n<ArgoverseVectorMap city_id="{int(city_id)}">\n']
    ways = []
    next_node = 0
    for row in range(len(lanes)):
        line = lanes.centerlines[row]
        refs = range(next_node, next_node + len(line))
        parts.extend(f'  <node id="{i}" x="{x!r}" y="{y!r}" />\n' for i, (x, y) in zip(refs, line.tolist()))
        next_node += len(line)
        left, right = (int(v) for v in (lanes.left_neighbor[row], lanes.right_neighbor[row]))
        tags = [("has_traffic_control", str(bool(lanes.has_traffic_control[row]))),
                ("turn_direction", TURN_DIRECTIONS[int(lanes.turn_direction[row])]),
                ("is_intersection", str(bool(lanes.is_intersection[row]))),
                ("l_neighbor_id", "None" if left == NO_LANE else str(left)),
                ("r_neighbor_id", "None" if right == NO_LANE else str(right))]
        body = [f'    <tag k="{k}" v="{v}" />\n' for k, v in tags]
        body += [f'    <nd ref="{i}" />\n' for i in refs]
        body += [f'    <tag k="predecessor" v="{int(p)}" />\n' for p in lanes.predecessors[row]]
        body += [f'    <tag k="successor" v="{int(s)}" />\n' for s in lanes.successors[row]]
        ways.append(f'  <way lane_id="{int(lanes.lane_ids[row])}">\n{"".join(body)}  </way>\n')
    atomic_write_text(path, "".join(parts) + "".join(ways) + "</ArgoverseVectorMap>\n")


# ------------------------------------------------------------------------------------------ dataset layout
def find_map_files(map_dir: str | Path) -> dict[str, Path]:
    """city -> vector-map XML path for every `pruned_argoverse_*_vector_map.xml` in `map_dir`."""
    found: dict[str, Path] = {}
    for xml_path in sorted(Path(map_dir).glob("pruned_argoverse_*_vector_map.xml")):
        match = _MAP_NAME.search(xml_path.name)
        if match is None:
            continue
        if match.group(1) in found:
            raise DataError(map_dir, f"two vector maps for city {match.group(1)}: {found[match.group(1)].name}, "
                                     f"{xml_path.name}")
        found[match.group(1)] = xml_path
    return found


def load_city_maps(map_dir: str | Path) -> dict[str, VectorMap]:
    """city -> VectorMap for every vector-map XML in `map_dir`."""
    return {city: read_vector_map_xml(p, city=city) for city, p in find_map_files(map_dir).items()}


def iter_sequence_files(root: str | Path, split: str) -> list[Path]:
    """The CSVs of `<root>/<split>/data/`, sorted numerically by stem when all stems are integers."""
    folder = Path(root) / split / "data"
    if not folder.is_dir():
        raise DataError(folder, f"no such split folder (expected <root>/{split}/data/*.csv)")
    files = list(folder.glob("*.csv"))
    if all(f.stem.isdigit() for f in files):
        return sorted(files, key=lambda f: int(f.stem))
    return sorted(files)
