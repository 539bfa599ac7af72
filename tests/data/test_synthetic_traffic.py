"""City version 2 traffic: no two bodies ever overlap, conflict zones are exclusive, parked cars and
pull-outs exist, lane changes are smooth. Checked with code independent of the simulation's own test."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fltp_flower.data.synthetic import CITIES, CITY_STYLES, city_network, generate_scenes
from fltp_flower.data.synthetic import traffic as T
from fltp_flower.data.synthetic.bodies import PEDESTRIAN_RADIUS
from fltp_flower.data.synthetic.conflicts import conflicts_of
from fltp_flower.data.synthetic.sensor import SWITCH_STRIDE
from fltp_flower.data.synthetic.traffic_overlaps import UnresolvedOverlap
from fltp_flower.data.synthetic.traffic_params import HALF, ZONE_MARGIN

PED_UID = 10**9  # pedestrians' uids start here (traffic.simulate)


def _inside(points: np.ndarray, centre: np.ndarray, heading: float, half: tuple[float, float]) -> np.ndarray:
    """(M,) points (M, 2) strictly inside the box."""
    c, s = np.cos(heading), np.sin(heading)
    d = points - centre
    along, across = d @ np.array([c, s]), d @ np.array([-s, c])
    return (np.abs(along) < half[0] - 1e-6) & (np.abs(across) < half[1] - 1e-6)


def _box_points(centre: np.ndarray, heading: float) -> np.ndarray:
    """A 13 x 7 grid over a vehicle box, corners included (an independent overlap test by sampling)."""
    a, b = np.meshgrid(np.linspace(-0.5, 0.5, 13) * T.VEHICLE_LENGTH, np.linspace(-0.5, 0.5, 7) * T.VEHICLE_WIDTH)
    c, s = np.cos(heading), np.sin(heading)
    local = np.stack([a.ravel(), b.ravel()], 1)
    return centre + local @ np.array([[c, s], [-s, c]])


def _sampled_overlaps(xy: np.ndarray, heading: np.ndarray) -> int:
    """Vehicle pairs (centres (N, 2)) where a sample point of one box lies inside the other."""
    half = (T.VEHICLE_LENGTH / 2, T.VEHICLE_WIDTH / 2)
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    count = 0
    for i, j in zip(*np.nonzero(np.triu(d < 5.0, 1))):
        if _inside(_box_points(xy[i], heading[i]), xy[j], heading[j], half).any() or _inside(
            _box_points(xy[j], heading[j]), xy[i], heading[i], half
        ).any():
            count += 1
    return count


@pytest.fixture(scope="module", params=CITIES)
def run(request):
    city = request.param
    net, style = city_network(city), CITY_STYLES[city]
    rng = np.random.default_rng(3)
    cfg = T.SimConfig(warmup_s=5.0, record_s=25.0, max_vehicles=600, density=20.0, inflow=0.2, parked_share=0.5)
    traffic, peds = T.start_traffic(net, style, cfg, rng)
    steps = []
    for _ in range(250):
        traffic.step(peds)
        live = np.flatnonzero(traffic.active)
        steps.append(
            {
                "xy": traffic.positions()[live], "heading": traffic.heading[live], "lane": traffic.lane[live],
                "s": traffic.s[live], "parked": traffic.parked[live], "uid": traffic.uid[live], "ped": peds.positions(),
                "shift": traffic._shift()[live],
            }
        )
    return city, net, traffic, steps


def test_no_two_vehicles_ever_overlap(run):
    _, _, traffic, steps = run
    overlaps = sum(_sampled_overlaps(st["xy"], st["heading"]) for st in steps[::2])
    assert overlaps == 0
    moving = np.mean([(~st["parked"]).sum() for st in steps])
    assert moving > 100  # a real city's worth of traffic was checked
    # the guarantee (putting bodies back) is a rare last resort, not the traffic model
    assert traffic.holds < 0.01 * moving * len(steps)


def test_no_vehicle_runs_over_a_pedestrian(run):
    """No pedestrian disc (r 0.3 m) touches a vehicle box: its centre is never within 0.3 m of the box."""
    _, _, _, steps = run
    grown = (T.VEHICLE_LENGTH / 2 + T.PEDESTRIAN_RADIUS, T.VEHICLE_WIDTH / 2 + T.PEDESTRIAN_RADIUS)
    close = 0
    for st in steps[::2]:
        if st["ped"].shape[0] == 0:
            continue
        d = np.linalg.norm(st["ped"][:, None] - st["xy"][None], axis=2)
        for p, v in zip(*np.nonzero(d < 3.5)):
            close += 1
            c, s = np.cos(st["heading"][v]), np.sin(st["heading"][v])
            rel = st["ped"][p] - st["xy"][v]
            local = np.abs(np.array([rel @ np.array([c, s]), rel @ np.array([-s, c])]))
            outside = np.maximum(local - np.array([T.VEHICLE_LENGTH / 2, T.VEHICLE_WIDTH / 2]), 0.0)
            assert (local >= np.array(grown)).any() or np.linalg.norm(outside) >= T.PEDESTRIAN_RADIUS - 1e-6


def test_vehicles_move_continuously_and_enter_along_their_lane(run):
    """Between two steps no vehicle jumps (its uid keeps one body; a freed slot is not refilled at once), and a
    vehicle's heading is its direction of motion or, standing or just entered, its lane's direction."""
    _, net, _, steps = run
    for a, b in itertools.pairwise(steps):
        _, ia, ib = np.intersect1d(a["uid"], b["uid"], return_indices=True)
        step = np.linalg.norm(b["xy"][ib] - a["xy"][ia], axis=1)
        assert step.max(initial=0.0) < 2.6  # 20 m/s at most, plus a lateral shift
        new = ~np.isin(b["uid"], a["uid"]) & ~b["parked"]
        for k in np.flatnonzero(new):
            lane, s = int(b["lane"][k]), float(b["s"][k])
            seg = min(int(s / net.spacing[lane]), net.points.shape[1] - 2)
            tangent = net.points[lane, seg + 1] - net.points[lane, seg]
            diff = np.angle(np.exp(1j * (b["heading"][k] - np.arctan2(tangent[1], tangent[0]))))
            assert abs(diff) < 0.35, (int(b["uid"][k]), float(diff))


def test_conflict_zones_are_held_by_one_side_at_a_time(run):
    """Two vehicles are never both inside the two zones of a conflict (crossing, merging or diverging)."""
    _, net, _, steps = run
    table = conflicts_of(net)
    assert table.lane.shape[0] > 0
    both = 0
    for st in steps:
        moving = ~st["parked"]
        lane, s = st["lane"][moving], st["s"][moving]
        for r in range(0, table.lane.shape[0], 2):  # rows come in (i, j), (j, i) pairs
            a = (lane == table.lane[r]) & (s > table.enter[r]) & (s < table.leave[r])
            b = (lane == table.other[r]) & (s > table.other_enter[r]) & (s < table.other_leave[r])
            both += bool(a.any() and b.any())
    assert both == 0


def test_parked_cars_stand_at_the_kerb_and_some_pull_out(run):
    _, net, _, steps = run
    parked_share = np.mean([st["parked"].mean() for st in steps])
    assert 0.2 < parked_share < 0.8
    first, last = steps[0], steps[-1]
    was_parked = set(first["uid"][first["parked"]].tolist())
    now_moving = set(last["uid"][~last["parked"]].tolist())
    if net.kerb_slots.shape[0] > 300:
        assert was_parked & now_moving  # pull-outs happened
    # a parked car stands still
    still = {u: xy for u, xy in zip(first["uid"][first["parked"]], first["xy"][first["parked"]])}
    for u, xy, p in zip(last["uid"], last["xy"], last["parked"]):
        if p and u in still:
            assert np.linalg.norm(xy - still[u]) < 1e-9


def test_lane_changes_move_sideways_smoothly(run):
    """The lateral offset of every moving vehicle changes by at most a few cm per step (no jumps, no kinks)."""
    _, _, _, steps = run
    jumps = []
    for a, b in itertools.pairwise(steps):
        _, ia, ib = np.intersect1d(a["uid"], b["uid"], return_indices=True)
        keep = ~a["parked"][ia] & ~b["parked"][ib] & (a["lane"][ia] == b["lane"][ib])
        jumps.append(np.abs(b["shift"][ib] - a["shift"][ia])[keep])
    jumps = np.concatenate(jumps)
    assert jumps.max() < 0.35  # 3.5 m in >= 3 s with a cosine profile: <= 0.19 m per step, plus corner cuts
    assert (jumps > 0.01).mean() > 0.001  # lane changes happen


@pytest.mark.parametrize("city", CITIES)
def test_generated_scenes_hold_no_overlapping_vehicles(city):
    """A few hundred scenes' ground truth: vehicle centres are never closer than a box width (1.9 m), a
    pedestrian never closer to a vehicle centre than half its width plus its radius."""
    scenes = generate_scenes(city, 150, seed=5, noise=False)
    assert len(scenes) == 150
    for scene in scenes:
        uids = np.array([int(t.rsplit("-", 1)[1]) for t in scene.track_ids]) % SWITCH_STRIDE
        vehicle = uids < PED_UID
        for step in range(scene.positions.shape[1]):
            ok = scene.valid[:, step]
            xy, veh = scene.positions[ok, step], vehicle[ok]
            d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
            np.fill_diagonal(d, np.inf)
            vv = d[np.ix_(veh, veh)]
            assert vv.min(initial=np.inf) >= T.VEHICLE_WIDTH - 1e-6, (scene.seq_id, step)
            pv = d[np.ix_(~veh, veh)]
            assert pv.min(initial=np.inf) >= T.VEHICLE_WIDTH / 2 + T.PEDESTRIAN_RADIUS - 1e-6, (scene.seq_id, step)


@pytest.mark.parametrize("city", CITIES)
def test_priority_rules_of_the_conflict_table(city):
    """Give-way entries yield to every lane they conflict with; a left turn yields to straight and right
    movements it crosses; equal ranks are first come, first served; rows come in mirrored pairs."""
    net = city_network(city)
    t = conflicts_of(net)
    turn = net.lanes.turn_direction
    low = net.stop_controlled | net.yield_controlled
    i, j = t.lane, t.other
    assert np.array_equal(i[0::2], j[1::2]) and np.array_equal(j[0::2], i[1::2])
    assert not (t.yields & t.first_come).any()
    # a give-way lane against a lane with priority always yields; the lane with priority never does
    major = ~low[j] & (turn[j] != 1)
    assert t.yields[low[i] & major].all()
    assert not t.yields[~low[i] & low[j]].any()
    left_vs_major = (turn[i] == 1) & ~low[i] & (turn[j] != 1) & ~low[j]
    assert left_vs_major.any() and t.yields[left_vs_major].all()
    assert t.first_come[(low[i] == low[j]) & ((turn[i] == 1) == (turn[j] == 1))].all()
    # crossing conflicts exist inside junctions: most junction connectors have some
    junction = net.lanes.is_intersection
    with_rows = np.zeros(net.num_lanes, bool)
    with_rows[i] = True
    assert with_rows[junction].mean() > 0.5


@pytest.mark.parametrize("city", CITIES)
def test_vehicles_that_give_way_enter_only_into_a_gap(city):
    """Gap acceptance: when a vehicle that must give way (left turn, stop or give-way line) enters a conflict
    zone, the nearest vehicle with priority arrives there no sooner than 2 s later (drivers accept 3-6 s;
    a waited-out deadlock may shorten it) in at least 95 % of the entries, and there are such entries."""
    net, style = city_network(city), CITY_STYLES[city]
    rng = np.random.default_rng(11)
    cfg = T.SimConfig(warmup_s=5.0, record_s=30.0, max_vehicles=600, density=20.0, inflow=0.25)
    traffic, peds = T.start_traffic(net, style, cfg, rng)
    table = conflicts_of(net)
    rows = np.flatnonzero(table.yields)
    line = table.enter[rows] - HALF - ZONE_MARGIN
    entered, short = 0, 0
    for _ in range(300):
        lane0, s0, active0 = traffic.lane.copy(), traffic.s.copy(), traffic.active.copy()
        traffic.step(peds)
        keys, speeds, _, lanes = traffic._entries()
        _, tta = traffic._zone_state(keys, speeds, lanes, table.other[rows], table.other_enter[rows], table.other_leave[rows])
        same = active0 & traffic.active & (lane0 == traffic.lane)
        for k, r in enumerate(rows):
            on = same & (traffic.lane == table.lane[r]) & (s0 < line[k]) & (traffic.s >= line[k])
            n = int(on.sum())
            entered += n
            short += n * bool(tta[k] < 2.0)
    assert entered >= 10
    assert short <= 0.05 * entered


# --------------------------------------------------------------------------- a walker on a parked car (issue 29)
def _walker_onto_parked_car(traffic: T._Traffic, peds: T.Pedestrians) -> int:
    """Move walker 0 to the sidewalk point nearest a parked car, inside the car's box; return that car's slot."""
    parked = np.flatnonzero(traffic.active & traffic.parked)
    seg = np.flatnonzero(peds.crossing < 0)
    a, b = peds.start[seg], peds.end[seg]
    best = (np.inf, -1, -1, 0.0)
    for car in parked:
        t = np.clip(np.einsum("ij,ij->i", traffic.xy[car] - a, b - a) / peds.length[seg] ** 2, 0.0, 1.0)
        d = np.linalg.norm(a + t[:, None] * (b - a) - traffic.xy[car], axis=1)
        k = int(np.argmin(d))
        if d[k] < best[0]:
            best = (float(d[k]), int(car), int(seg[k]), float(t[k] * peds.length[seg[k]]))
    dist, car, edge, s = best
    assert dist < T.VEHICLE_WIDTH / 2 + PEDESTRIAN_RADIUS, f"no parked car within reach of a sidewalk ({dist:.2f} m)"
    peds.edge[0], peds.s[0], peds.pause[0] = edge, s, 100.0  # and it stands there
    peds._before = (peds.edge.copy(), peds.s.copy(), peds.sign.copy())
    return car


@pytest.fixture()
def walker_on_car():
    net, style = city_network("SUBURB"), CITY_STYLES["SUBURB"]
    cfg = T.SimConfig(warmup_s=1.0, record_s=1.0, max_vehicles=300, density=10.0, inflow=0.1, parked_share=0.9)
    traffic = T._Traffic(net, style, cfg, np.random.default_rng(5))
    peds = T.Pedestrians(net, 1.0, np.random.default_rng(6), first_uid=PED_UID)
    car = _walker_onto_parked_car(traffic, peds)
    assert T._Traffic._overlap_keys(traffic, traffic.xy, traffic.heading, peds.positions()).shape[0] > 0
    return traffic, peds, car


def test_an_initial_overlap_with_a_walker_is_named_not_a_hang(walker_on_car):
    """The case of the hung `large` chunk: before the first step a walker stands on a parked car. Putting bodies
    back cannot remove that overlap; the step says so (step, bodies) instead of looping for ever."""
    traffic, peds, car = walker_on_car
    with pytest.raises(UnresolvedOverlap, match=rf"step 0: bodies {car}-{traffic.slots}\b"):
        traffic.step(peds)


def test_the_start_leaves_out_a_vehicle_standing_on_a_walker(walker_on_car):
    traffic, peds, car = walker_on_car
    live_before = int(traffic.active.sum())
    traffic.leave_out_overlapping(peds.positions())
    assert not traffic.active[car] and int(traffic.active.sum()) == live_before - 1  # that car alone
    for _ in range(20):
        traffic.step(peds)
        assert traffic.pairs.shape[0] == 0  # the guarantee holds from the first step on


def test_the_chunk_that_hung_large_completes(monkeypatch):
    """`large`, seed 0, chunk SUBURB/train/5: its third simulation run starts with a pedestrian on a parked car
    (it hung `fltp data generate --preset large` at 25 of 48 chunks)."""
    from fltp_flower.data.synthetic.generate import chunk_scenes, plan_chunks
    from fltp_flower.data.synthetic.presets import get_preset

    spec = plan_chunks(get_preset("large"), 0)[25]
    assert (spec.city, spec.split, spec.index) == ("SUBURB", "train", 5)
    left_out: list[int] = []
    original = T._Traffic.leave_out_overlapping

    def counting(self, peds_xy):
        before = int(self.active.sum())
        original(self, peds_xy)
        left_out.append(before - int(self.active.sum()))

    monkeypatch.setattr(T._Traffic, "leave_out_overlapping", counting)
    scenes = chunk_scenes(spec, with_lanes=False)
    assert len(scenes) == spec.n
    assert left_out[-1] >= 1  # the walker's car was left out at the start (not put back for ever)
