"""Geometry of the built-in synthetic cities: curved roads, junction types, no overlapping lanes, parking
slots, crosswalks and sidewalks clear of the traffic, smooth connectors, consistent topology."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from scipy.spatial import cKDTree

from fltp_flower.data.synthetic import CITIES, city_network
from fltp_flower.data.synthetic.cities import _suburb, _urban, city_layout
from fltp_flower.data.synthetic.geometry import Curve, keyhole, segment_distance
from fltp_flower.data.synthetic.network import SIM_POINTS, TURN_LEFT, TURN_NONE, TURN_RIGHT
from fltp_flower.data.synthetic.road_parts import LATERAL_ACCEL
from fltp_flower.data.synthetic.roads import NetworkBuilder

OLD_LANE_KM = {"URBAN": 38.08, "SUBURB": 23.25}  # total lane length of city version 1
CLEAR = 2.5  # m


def _samples(segments: np.ndarray, step: float = 0.5) -> np.ndarray:
    """(M, 2) points every `step` m along (S, 2, 2) segments."""
    out = []
    for a, b in segments:
        n = max(2, int(np.linalg.norm(b - a) / step) + 1)
        out.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    return np.concatenate(out) if out else np.zeros((0, 2))


def _heading(points: np.ndarray) -> np.ndarray:
    d = np.diff(points, axis=-2)
    return np.unwrap(np.arctan2(d[..., 1], d[..., 0]), axis=-1)


# ---------------------------------------------------------------------------------------------- curves
def test_curves_are_exact_and_tangent_continuous():
    c = Curve.through([(0, 0), (100, 0), (200, 60), (300, 60)], radius=80.0)
    pts, tan = c.at(np.linspace(0.0, c.length, 4001))
    np.testing.assert_allclose(pts[[0, -1]], [[0, 0], [300, 60]], atol=1e-9)
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    np.testing.assert_allclose(step, c.length / 4000, rtol=1e-6)  # parameterised by arc length
    assert np.degrees(np.abs(np.diff(_heading(pts)))).max() < 0.1  # no corner anywhere
    np.testing.assert_allclose(np.linalg.norm(tan, axis=1), 1.0)
    arc = Curve.arc((0, 0), (100, 0), np.pi / 2)
    np.testing.assert_allclose(arc.point(arc.length), [100, 0], atol=1e-9)
    np.testing.assert_allclose(arc.tangent(0.0), [np.sqrt(0.5), -np.sqrt(0.5)], atol=1e-12)
    back = c.sub(30.0, 250.0).reversed()
    np.testing.assert_allclose(back.point(0.0), c.point(250.0), atol=1e-9)
    np.testing.assert_allclose(back.tangent(0.0), -c.tangent(250.0), atol=1e-12)
    loop = keyhole(np.zeros(2), np.array([1.0, 0.0]), 3.5, 6.0)
    end, tangent = loop.at(loop.length)
    np.testing.assert_allclose(end[0], [0.0, 3.5], atol=1e-9)
    np.testing.assert_allclose(tangent[0], [-1.0, 0.0], atol=1e-9)


def test_curved_road_lanes_stay_one_width_apart_and_join_tangentially():
    b = NetworkBuilder("TEST", lane_id_base=1000)
    w, mid, e = b.node(0, 0, "end"), b.node(200, 40, "signal"), b.node(400, 0, "end")
    b.road(w, mid, (2, 2), via=[(100, 60)], radius=120.0)
    b.road(mid, e, (2, 2), bend=np.deg2rad(-20.0))
    b.road(mid, b.node(230, 200, "end"), (1, 1), cls="residential")
    net = b.build()
    lanes = net.lanes
    for r in range(len(lanes)):
        right = int(net.right_row[r])
        if right >= 0:
            np.testing.assert_allclose(
                np.linalg.norm(lanes.centerlines[r] - lanes.centerlines[right], axis=1), 3.5
            )
    heading = _heading(net.points)
    for r in range(len(lanes)):
        for s in net.successor_rows[r][net.successor_rows[r] >= 0]:
            jump = abs(np.angle(np.exp(1j * (heading[s, 0] - heading[r, -1]))))
            rate = abs(heading[s, 1] - heading[s, 0]) + abs(heading[r, -1] - heading[r, -2])
            assert jump <= rate + np.deg2rad(0.5)  # tangential: no more turn across the join than beside it
    np.testing.assert_allclose(net.spacing * (SIM_POINTS - 1), net.length)


# ---------------------------------------------------------------------------------------------- cities
@pytest.mark.parametrize("city", CITIES)
def test_city_lane_length_stays_near_version_one(city):
    net, _ = {"URBAN": _urban, "SUBURB": _suburb}[city]()
    km = float(net.length.sum()) / 1000.0
    assert OLD_LANE_KM[city] / 1.5 < km < OLD_LANE_KM[city] * 1.5


@pytest.mark.parametrize("city", CITIES)
def test_each_city_mixes_road_classes_with_realistic_limits(city):
    net, layout = city_network(city), city_layout(city)
    road = layout.lane_class != "connector"
    bands = {"residential": (8.5, 10.0), "collector": (12.5, 14.0), "arterial": (15.0, 17.0)}
    for cls, (lo, hi) in bands.items():
        limits = net.speed_limit[road & (layout.lane_class == cls)]
        assert limits.shape[0] > 0, cls
        assert lo <= limits.min() and limits.max() <= hi, cls
    curved = [c for c in layout.road_curve if c.max_turn() > np.deg2rad(10.0)]
    assert len(curved) >= 2  # curved streets


def _junction_angles(city: str) -> np.ndarray:
    """Acute angles (degrees) between the arms of every junction (3+ arms) of a city."""
    layout = city_layout(city)
    arms: dict[int, list[np.ndarray]] = {}
    node_xy = layout.node_xy
    for curve in layout.road_curve:
        for s, sign in ((0.0, 1.0), (curve.length, -1.0)):
            p = curve.point(s)
            n = int(np.argmin(np.linalg.norm(node_xy - p, axis=1)))
            arms.setdefault(n, []).append(sign * curve.tangent(s))
    out = []
    for n, us in arms.items():
        if len(us) < 3 or layout.node_kind[n] in ("merge", "ring"):
            continue
        for i in range(len(us)):
            for j in range(i + 1, len(us)):
                a = np.degrees(np.arccos(np.clip(abs(float(np.dot(us[i], us[j]))), 0, 1)))
                out.append(a)
    return np.array(out)


@pytest.mark.parametrize("city", CITIES)
def test_junction_types(city):
    net, layout = city_network(city), city_layout(city)
    kinds = set(layout.node_kind.tolist())
    assert {"signal", "ring"} <= kinds
    assert (
        {"stop", "allstop"} <= kinds
        if city == "URBAN"
        else {"stop", "yield", "free", "culdesac", "merge"} <= kinds
    )
    angles = _junction_angles(city)
    assert ((angles > 40) & (angles < 80)).any()  # skewed junctions
    inter = net.lanes.is_intersection
    # the roundabout: ring connectors are junction lanes; entries give way, the ring has priority
    ring = np.flatnonzero(layout.node_kind == "ring")
    at_ring = np.isin(layout.lane_node, ring)
    assert at_ring.sum() >= 12 and inter[at_ring].all()
    row = {int(lane_id): r for r, lane_id in enumerate(net.lanes.lane_ids)}
    pred_class = np.array([layout.lane_class[row[p[0]]] if p else "" for p in net.lanes.predecessors])
    entries = at_ring & (pred_class != "ring")
    assert entries.any() and net.yield_controlled[entries].all()
    assert not net.yield_controlled[at_ring & (pred_class == "ring")].any()
    assert not net.stop_controlled[at_ring].any() and (net.signal_node[at_ring] < 0).all()
    assert not (net.yield_controlled & net.stop_controlled).any()
    # rare U-turns (URBAN) and cul-de-sac loops (SUBURB)
    loops = np.flatnonzero(layout.lane_loop)
    assert loops.shape[0] > 0
    if city == "URBAN":
        assert (net.lanes.turn_direction[loops] == TURN_LEFT).all() and inter[loops].all()
        for loop in loops:
            pred = row[net.lanes.predecessors[loop][0]]
            k = int(np.flatnonzero(net.successor_rows[pred] == loop)[0])
            prob = net.successor_cumprob[pred, k] - (net.successor_cumprob[pred, k - 1] if k else 0.0)
            assert 0.005 < prob < 0.05
    turns = set(net.lanes.turn_direction[inter].tolist())
    assert {TURN_NONE, TURN_LEFT, TURN_RIGHT} <= turns


def _lane_relations(net) -> set[tuple[int, int]]:
    """Pairs of lane rows allowed to come close: predecessor/successor, neighbours, siblings."""
    pairs: set[tuple[int, int]] = set()
    preds: dict[int, list[int]] = {}
    for r in range(net.num_lanes):
        succ = [int(s) for s in net.successor_rows[r] if s >= 0]
        for s in succ:
            pairs.add((r, s))
            preds.setdefault(s, []).append(r)
        for a in succ:
            for b in succ:
                pairs.add((a, b))
        for nb in (int(net.left_row[r]), int(net.right_row[r])):
            if nb >= 0:
                pairs.add((r, nb))
    for ps in preds.values():
        for a in ps:
            for b in ps:
                pairs.add((a, b))
    return pairs | {(b, a) for a, b in pairs}


@pytest.mark.parametrize("city", CITIES)
def test_lanes_of_different_roads_do_not_overlap_outside_junctions(city):
    net, layout = city_network(city), city_layout(city)
    pts = net.points.reshape(-1, 2)
    owner = np.repeat(np.arange(net.num_lanes), SIM_POINTS)
    tree = cKDTree(pts)
    close = tree.query_pairs(CLEAR, output_type="ndarray")
    a, b = owner[close[:, 0]], owner[close[:, 1]]
    keep = a != b
    a, b = a[keep], b[keep]
    same_junction = (layout.lane_node[a] >= 0) & (layout.lane_node[a] == layout.lane_node[b])
    allowed = _lane_relations(net)
    bad = {
        (int(x), int(y))
        for x, y in zip(a[~same_junction], b[~same_junction])
        if (int(x), int(y)) not in allowed
    }
    assert not bad, sorted(bad)[:10]


@pytest.mark.parametrize("city", CITIES)
def test_connectors_are_smooth_and_respect_the_lateral_acceleration_cap(city):
    net = city_network(city)
    heading = _heading(net.points)
    step = np.degrees(np.abs(np.diff(heading, axis=1)))
    assert step.max() < 25.0
    turn = np.abs(heading[:, -1] - heading[:, 0])
    curved = turn > 0.05
    cap = np.sqrt(LATERAL_ACCEL * net.length[curved] / turn[curved])
    assert (net.speed_limit[curved] <= cap + 1e-9).all()


@pytest.mark.parametrize("city", CITIES)
def test_every_lane_is_reachable_and_leads_out(city):
    net = city_network(city)
    n = net.num_lanes
    seen = np.zeros(n, bool)
    seen[net.entry_rows] = True
    queue = deque(net.entry_rows.tolist())
    while queue:
        r = queue.popleft()
        for s in net.successor_rows[r]:
            if s >= 0 and not seen[s]:
                seen[s] = True
                queue.append(int(s))
    assert seen.all()
    preds: list[list[int]] = [[] for _ in range(n)]
    for r in range(n):
        for s in net.successor_rows[r]:
            if s >= 0:
                preds[int(s)].append(r)
    exits = np.flatnonzero((net.successor_rows < 0).all(1))
    out = np.zeros(n, bool)
    out[exits] = True
    queue = deque(exits.tolist())
    while queue:
        r = queue.popleft()
        for p in preds[r]:
            if not out[p]:
                out[p] = True
                queue.append(p)
    assert out.all()
    layout = city_layout(city)
    ends = layout.node_xy[layout.node_kind == "end"]
    for r in exits:  # a lane without successors leaves the city at a boundary end
        assert np.linalg.norm(ends - net.points[r, -1], axis=1).min() < 7.5
    for r in net.entry_rows:
        assert np.linalg.norm(ends - net.points[r, 0], axis=1).min() < 7.5


@pytest.mark.parametrize("city", CITIES)
def test_kerb_slots_lie_beside_their_lane_and_clear_of_traffic(city):
    net, layout = city_network(city), city_layout(city)
    slots, lane, s = net.kerb_slots, net.kerb_lane, net.kerb_s
    assert slots.shape[0] >= {"URBAN": 300, "SUBURB": 200}[city]
    assert lane.shape == s.shape == slots.shape[:1] and lane.dtype == np.int64
    assert set(layout.lane_class[lane].tolist()) <= {"residential", "collector"}
    assert ((s >= 0) & (s <= net.length[lane])).all()
    # where the simulation puts a parked car: the lane point at kerb_s, 2.85 m to the right
    u = s / net.spacing[lane]
    seg = np.clip(u.astype(np.int64), 0, SIM_POINTS - 2)
    p0, p1 = net.points[lane, seg], net.points[lane, seg + 1]
    tangent = (p1 - p0) / np.linalg.norm(p1 - p0, axis=1, keepdims=True)
    xy = p0 + (u - seg)[:, None] * (p1 - p0) + np.stack([tangent[:, 1], -tangent[:, 0]], axis=1) * 2.85
    np.testing.assert_allclose(xy, slots[:, :2], atol=0.05)
    dh = np.angle(np.exp(1j * (slots[:, 2] - np.arctan2(tangent[:, 1], tangent[:, 0]))))
    assert np.degrees(np.abs(dh)).max() < 2.0
    d, _ = cKDTree(net.points.reshape(-1, 2)).query(slots[:, :2])
    assert d.min() >= CLEAR
    pair_d, _ = cKDTree(slots[:, :2]).query(slots[:, :2], k=2)
    assert pair_d[:, 1].min() >= 6.5
    area = np.linalg.norm(slots[:, None, :2] - layout.node_xy[None], axis=2) - layout.node_radius[None]
    assert area.min() >= 11.9
    for a, b in net.crosswalks:
        assert segment_distance(slots[:, :2], a, b).min() >= 11.9


@pytest.mark.parametrize("city", CITIES)
def test_crosswalks_and_sidewalks_keep_pedestrians_off_the_driving_lanes(city):
    net, layout = city_network(city), city_layout(city)
    tree = cKDTree(net.points.reshape(-1, 2))
    walks, xings = net.sidewalks, net.crosswalks
    assert walks.shape[0] > 0 and xings.shape[0] > 0
    if city == "URBAN":
        assert xings.shape[0] >= 100
    d, _ = tree.query(_samples(walks))
    assert d.min() >= 2.0  # a lane is 3.5 m wide: 1.75 m each side of its centerline
    # crosswalks lie inside junction areas (between the stop line and the junction), over connectors only
    middle = xings.mean(axis=1)
    area = np.linalg.norm(middle[:, None] - layout.node_xy[None], axis=2) - layout.node_radius[None]
    assert (area.min(axis=1) < 0).all()
    road_pts = net.points[layout.lane_class != "connector"].reshape(-1, 2)
    d_road, _ = cKDTree(road_pts).query(_samples(xings))
    assert d_road.min() >= 2.0
    assert (
        np.linalg.norm(xings[:, 1] - xings[:, 0], axis=1) >= 9.0 - 1e-6
    ).all()  # kerb to kerb of a 1+1 road + 2 m
    # every crosswalk end meets a sidewalk end (pedestrians walk on across)
    ends = walks.reshape(-1, 2)
    d_end, _ = cKDTree(ends).query(xings.reshape(-1, 2))
    assert d_end.max() <= 2.0 + 1e-6


def test_sidewalks_follow_curves_in_short_segments():
    net = city_network("SUBURB")
    length = np.linalg.norm(net.sidewalks[:, 1] - net.sidewalks[:, 0], axis=1)
    assert length.max() <= 30.0
    d, _ = cKDTree(net.sidewalks[:, 0]).query(net.sidewalks[:, 1])
    assert (d < 1e-6).mean() > 0.5  # most segments continue one another (chains)
