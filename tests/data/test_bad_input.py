"""Every bad-input case of the readers gives a DataError naming the file and the problem."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from fltp_flower.data.argoverse_v1 import read_sequence_csv, read_vector_map_xml
from fltp_flower.data.argoverse_v2 import read_av2_map_json, read_av2_scenario
from fltp_flower.data.errors import DataError
from fltp_flower.data.plausibility import MAX_ABS_COORDINATE, MAX_SPEED, check_plausible_tracks
from fltp_flower.data.scene import NUM_STEPS

MAP_NAME = "pruned_argoverse_PIT_10314_vector_map.xml"
GOOD_WAY = """<way lane_id="{lane}">
  <tag k="has_traffic_control" v="{traffic}" /><tag k="turn_direction" v="{turn}" />
  <tag k="is_intersection" v="False" /><tag k="l_neighbor_id" v="None" /><tag k="r_neighbor_id" v="None" />
  {refs}
</way>"""


def _expect(path: Path, pattern: str, read, *args) -> DataError:
    with pytest.raises(DataError) as info:
        read(path, *args)
    message = str(info.value)
    assert path.name in message, message
    assert re.search(pattern, info.value.problem), info.value.problem
    return info.value


def _edit(rows: list[list[str]], column: int, index: int, value: str) -> list[list[str]]:
    rows[index][column] = value
    return rows


def _xml(body: str) -> str:
    nodes = "".join(f'<node id="{i}" x="{i}.0" y="0.0" />' for i in range(3))
    return f"<ROOT>{nodes}{body}</ROOT>"


def _way(lane: str = "1", traffic: str = "False", turn: str = "NONE", refs: str = '<nd ref="0" /><nd ref="1" />'):
    return GOOD_WAY.format(lane=lane, traffic=traffic, turn=turn, refs=refs)


CSV_CASES = {
    "missing_y": (lambda r: [x[:4] + x[5:] for x in r], "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,CITY_NAME",
                  r"missing column\(s\) Y\b"),
    "missing_two": (lambda r: [x[1:3] + x[5:] for x in r], "TRACK_ID,OBJECT_TYPE,CITY_NAME",
                    r"missing column\(s\) TIMESTAMP, X, Y"),
    "text_x": (lambda r: _edit(r, 3, 7, "abc"), None, r"column X .*'abc'.*data row 8 \(line 9\)"),
    "empty_y": (lambda r: _edit(r, 4, 3, ""), None, r"column Y .*data row 4"),
    "nan_x": (lambda r: _edit(r, 3, 5, "nan"), None, r"column X .*data row 6"),
    "text_timestamp": (lambda r: _edit(r, 0, 2, "12:00"), None, r"column TIMESTAMP .*'12:00'.*data row 3"),
    "no_agent": (lambda r: [x for x in r if x[2] != "AGENT"], None, r"no AGENT"),
    "two_agents": (lambda r: [x[:2] + ["AGENT"] + x[3:] if x[1] == "o1" else x for x in r], None,
                   r"2 AGENT tracks"),
    "no_av": (lambda r: [x for x in r if x[2] != "AV"], None, r"no AV"),
    "49_timestamps": (lambda r: [x for x in r if not x[0].startswith("104.9")], None, r"49 unique timestamps"),
    "51_timestamps": (lambda r: r + [["200.0", "ag", "AGENT", "1.0", "1.0", "PIT"]], None, r"51 unique timestamps"),
    "duplicate_row": (lambda r: r[:5] + [r[3]] + r[5:], None, r"duplicate \(TRACK_ID, TIMESTAMP\).*line 7"),
    "two_cities": (lambda r: _edit(r, 5, 9, "MIA"), None, r"more than one CITY_NAME"),
    "header_only": (lambda r: [], None, r"empty file"),
    "mixed_type": (lambda r: _edit(r, 2, 0, "OTHERS"), None, r"track av has more than one OBJECT_TYPE"),
    "unknown_type": (lambda r: [x[:2] + ["CAR"] + x[3:] if x[1] == "o1" else x for x in r], None,
                     r"unknown OBJECT_TYPE.*CAR"),
    "empty_track_id": (lambda r: _edit(r, 1, 4, ""), None, r"TRACK_ID is empty at data row 5"),
    # row 7 is track "ag" at step 3 (x = 6.0 m; it moves 2 m per 0.1 s, from x = 4.0 m at step 2)
    "far_coordinate": (lambda r: _edit(r, 3, 7, "2000000.0"), None,
                       r"track ag: coordinate \(2000000\.0, 5\.0\) at TIMESTAMP 100\.3 is beyond \+-1e\+06 m"),
    "teleport": (lambda r: _edit(r, 3, 7, "204.0"), None,
                 (r"track ag: moves 200\.00 m in 0\.1000 s from TIMESTAMP 100\.2 to TIMESTAMP 100\.3 "
                  r"\(2000 m/s, limit 150 m/s\); 1 such track")),
}


@pytest.mark.parametrize("case", sorted(CSV_CASES))
def test_bad_csv(case: str, tmp_path: Path, small_rows, write_csv) -> None:
    mutate, header, pattern = CSV_CASES[case]
    path = write_csv(tmp_path / f"{case}.csv", mutate(small_rows),
                     *(() if header is None else (header,)))
    _expect(path, pattern, read_sequence_csv)


def test_the_unmutated_small_csv_is_valid(tmp_path: Path, small_rows, write_csv) -> None:
    scene = read_sequence_csv(write_csv(tmp_path / "ok.csv", small_rows))
    assert scene.track_ids.tolist() == ["av", "ag", "o1"] and scene.valid.sum(axis=1).tolist() == [50, 50, 5]


def test_speed_is_judged_over_the_actual_time_between_observations(tmp_path: Path, small_rows, write_csv) -> None:
    """200 m between two observations 2 s apart (100 m/s, a tracker gap) passes; the same 200 m in 0.1 s does not."""
    rows = [r for r in small_rows if r[1] != "o1" or r[0] == "101.000000"]  # o1 at (-3, 5) on step 10 only
    gap = rows + [["103.000000", "o1", "OTHERS", "197.0", "5.0", "PIT"]]  # step 30
    scene = read_sequence_csv(write_csv(tmp_path / "gap.csv", gap))
    assert np.flatnonzero(scene.valid[2]).tolist() == [10, 30] and scene.positions[2, 30, 0] == 197.0
    jump = rows + [["101.100000", "o1", "OTHERS", "197.0", "5.0", "PIT"]]  # step 11
    _expect(write_csv(tmp_path / "jump.csv", jump), r"track o1: moves 200\.00 m in 0\.1000 s", read_sequence_csv)


def test_timestamps_must_increase(scene_factory) -> None:
    scene = scene_factory(np.zeros((2, NUM_STEPS, 2)), np.ones((2, NUM_STEPS), bool))
    stamps = scene.timestamps.copy()
    stamps[5] = stamps[4]  # dt = 0: no speed can be computed
    with pytest.raises(DataError, match=r"hand\.csv: timestamps not strictly increasing: TIMESTAMP 1000\.4"):
        check_plausible_tracks("hand.csv", replace(scene, timestamps=stamps))
    check_plausible_tracks("hand.csv", scene)


def test_real_samples_are_well_inside_the_bounds(argoverse_csvs: list[Path], av2_scenario_dir: Path) -> None:
    """The bounds keep a margin over the real data (v1.1 tracker jumps reach 92.9 m/s apparent)."""
    fastest, farthest = 0.0, 0.0
    for scene in [read_sequence_csv(p) for p in argoverse_csvs] + [read_av2_scenario(av2_scenario_dir)]:
        for n in range(scene.num_agents):
            steps = np.flatnonzero(scene.valid[n])
            xy = scene.positions[n, steps]
            farthest = max(farthest, float(np.abs(xy).max()))
            if steps.size > 1:
                speed = np.hypot(*np.diff(xy, axis=0).T) / np.diff(scene.timestamps[steps])
                fastest = max(fastest, float(speed.max()))
    assert 90.0 < fastest < MAX_SPEED / 1.5 and farthest < MAX_ABS_COORDINATE / 100


def test_empty_and_missing_csv(tmp_path: Path) -> None:
    empty = tmp_path / "zero.csv"
    empty.write_bytes(b"")
    _expect(empty, r"empty file", read_sequence_csv)
    _expect(tmp_path / "absent.csv", r"cannot read file", read_sequence_csv)


XML_CASES = {
    "not_xml": ("this is not xml at all", r"not XML"),
    "truncated": (_xml(_way())[:-20], r"not XML or truncated"),
    "unknown_element": (_xml("<relation id='1' />" + _way()), r"unknown element <relation>"),
    "unknown_child": (_xml(_way(refs='<nd ref="0" /><nd ref="1" /><member ref="1" />')), r"unknown element <member>"),
    "unknown_node_ref": (_xml(_way(refs='<nd ref="0" /><nd ref="9" />')), r"nd ref 9 to an unknown node"),
    "node_after_way": (_xml(_way(refs='<nd ref="0" /><nd ref="5" />')) .replace("</ROOT>", '<node id="5" x="1" y="1" />'
                                                                             "</ROOT>"), r"nd ref 5 to an unknown node"),
    "bad_boolean": (_xml(_way(traffic="yes")), r"has_traffic_control has bad boolean 'yes'"),
    "bad_turn": (_xml(_way(turn="UTURN")), r"bad turn_direction 'UTURN'"),
    "no_lane_id": (_xml(_way().replace('lane_id="1"', 'id="1"')), r"way element without lane_id"),
    "one_point": (_xml(_way(refs='<nd ref="0" />')), r"lane 1 has 1 centerline point"),
    "missing_tag": (_xml(_way().replace('<tag k="is_intersection" v="False" />', "")), r"missing tag is_intersection"),
    "bad_node": (_xml(_way()).replace('x="1.0"', 'x="east"'), r"node 1: missing or non-numeric x/y"),
    "duplicate_lane": (_xml(_way() + _way()), r"duplicate lane_id 1"),
}


@pytest.mark.parametrize("case", sorted(XML_CASES))
def test_bad_xml_map(case: str, tmp_path: Path) -> None:
    text, pattern = XML_CASES[case]
    folder = tmp_path / case
    folder.mkdir()
    path = folder / MAP_NAME
    path.write_text(text)
    _expect(path, pattern, read_vector_map_xml)


def test_the_good_xml_way_is_valid(tmp_path: Path) -> None:
    path = tmp_path / MAP_NAME
    path.write_text(_xml(_way()))
    assert read_vector_map_xml(path).lanes.lane_ids.tolist() == [1]
    odd = tmp_path / "mymap.xml"
    odd.write_text(_xml(_way()))
    _expect(odd, r"cannot infer the city", read_vector_map_xml)


def _copy_scenario(src: Path, dst: Path) -> tuple[Path, Path]:
    shutil.copytree(src, dst)
    return next(dst.glob("scenario_*.parquet")), next(dst.glob("log_map_archive_*.json"))


def test_bad_av2_scenario(av2_scenario_dir: Path, tmp_path: Path) -> None:
    parquet, archive = _copy_scenario(av2_scenario_dir, tmp_path / "no_av")
    frame = pd.read_parquet(parquet)
    frame[frame["track_id"] != "AV"].to_parquet(parquet)
    _expect(tmp_path / "no_av", r"no AV track", read_av2_scenario)

    parquet, archive = _copy_scenario(av2_scenario_dir, tmp_path / "no_focal")
    frame.assign(focal_track_id="nobody").to_parquet(parquet)
    _expect(tmp_path / "no_focal", r"focal track nobody has no step in timesteps 30\.\.79", read_av2_scenario)

    parquet, archive = _copy_scenario(av2_scenario_dir, tmp_path / "duplicate")
    pd.concat([frame, frame.iloc[[0]]]).to_parquet(parquet)
    _expect(tmp_path / "duplicate", r"duplicate \(track_id, timestep\)", read_av2_scenario)

    parquet, archive = _copy_scenario(av2_scenario_dir, tmp_path / "no_column")
    frame.drop(columns=["position_x"]).to_parquet(parquet)
    _expect(tmp_path / "no_column", r"missing column\(s\) position_x", read_av2_scenario)

    parquet, archive = _copy_scenario(av2_scenario_dir, tmp_path / "not_parquet")
    parquet.write_text("not parquet")
    _expect(tmp_path / "not_parquet", r"not a readable parquet", read_av2_scenario)

    parquet, archive = _copy_scenario(av2_scenario_dir, tmp_path / "far")
    frame.assign(position_x=frame["position_x"].mask(frame["track_id"].eq("AV") & frame["timestep"].eq(40),
                                                     2e6)).to_parquet(parquet)
    _expect(tmp_path / "far", r"track AV: coordinate \(2000000\.0, .*\) at timestep 40 is beyond", read_av2_scenario)

    parquet, archive = _copy_scenario(av2_scenario_dir, tmp_path / "teleport")
    at = frame["track_id"].eq("AV") & frame["timestep"].eq(60)
    frame.assign(position_y=frame["position_y"].mask(at, frame["position_y"] + 200.0)).to_parquet(parquet)
    _expect(tmp_path / "teleport", r"track AV: moves 2\d\d\.\d\d m in 0\.1000 s from timestep 59 to timestep 60",
            read_av2_scenario)

    parquet, archive = _copy_scenario(av2_scenario_dir, tmp_path / "no_map")
    archive.unlink()
    _expect(tmp_path / "no_map", r"exactly one log_map_archive_\*\.json, found 0", read_av2_scenario)


def test_bad_av2_map_json(av2_scenario_dir: Path, tmp_path: Path) -> None:
    source = json.loads(next(av2_scenario_dir.glob("log_map_archive_*.json")).read_text())
    cases = {
        "truncated": (json.dumps(source)[:-40], r"not valid JSON"),
        "no_lanes": (json.dumps({"drivable_areas": {}}), r"no 'lane_segments'"),
    }
    lane_key = next(iter(source["lane_segments"]))
    one_point = json.loads(json.dumps(source))
    one_point["lane_segments"][lane_key]["centerline"] = one_point["lane_segments"][lane_key]["centerline"][:1]
    cases["one_point"] = (json.dumps(one_point), rf"lane {lane_key}: centerline has 1 point")
    no_line = json.loads(json.dumps(source))
    for key in ("centerline", "left_lane_boundary"):
        del no_line["lane_segments"][lane_key][key]
    cases["no_centerline"] = (json.dumps(no_line), r"neither a centerline nor left/right lane boundaries")
    bad_bool = json.loads(json.dumps(source))
    bad_bool["lane_segments"][lane_key]["is_intersection"] = "no"
    cases["bad_bool"] = (json.dumps(bad_bool), r"is_intersection 'no' is not a boolean")
    for name, (text, pattern) in cases.items():
        path = tmp_path / f"log_map_archive_{name}.json"
        path.write_text(text)
        _expect(path, pattern, read_av2_map_json)
