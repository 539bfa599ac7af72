"""Vectorised traffic simulation on a `RoadNetwork`: IDM car-following, signals, stop signs, give-way at
conflict zones with gap acceptance, yielding to pedestrians on crosswalks, smooth lane changes, parked
vehicles that pull out and vehicles that pull in, per-driver lateral offsets and corner cutting.

One `simulate` call runs a whole city for warm-up + recording time; every per-step operation is a numpy
array operation over all vehicle slots (no per-vehicle Python loop). A vehicle that leaves the city frees
its slot; a newly entering vehicle gets a new, never reused track uid.

No two bodies ever overlap: after every step the new vehicle boxes and pedestrian discs are checked
(`bodies.overlapping`), and every body that would overlap another is put back where it was, standing
(`_Traffic.step`), until none does. The yielding rules make such holds rare; they are the guarantee.

Files: `traffic_params` (the rules' numbers, `SimConfig`), `traffic_state` (`_Traffic`: the state and its step),
`traffic_queries` (route entries, zones, yield gaps), `traffic_moves` (lane changes, kerb moves),
`traffic_overlaps` (the no-overlap guarantee); this module records a run (`simulate`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fltp_flower.data.synthetic.bodies import PEDESTRIAN_RADIUS, VEHICLE_LENGTH, VEHICLE_WIDTH
from fltp_flower.data.synthetic.cities import CityStyle
from fltp_flower.data.synthetic.network import RoadNetwork
from fltp_flower.data.synthetic.pedestrians import Pedestrians
from fltp_flower.data.synthetic.traffic_params import DT, SimConfig
from fltp_flower.data.synthetic.traffic_state import _Traffic

__all__ = ["DT", "PEDESTRIAN_RADIUS", "VEHICLE_LENGTH", "VEHICLE_WIDTH", "SimConfig", "SimRecord", "simulate"]


@dataclass(frozen=True)
class SimRecord:
    """Recorded steps. S steps, A = V vehicle slots + Q pedestrians.

    Attributes:
        positions: (S, A, 2) float64 city-frame xy (0 where inactive).
        uid: (S, A) int64 track uid, -1 where the slot is inactive. Uids are never reused.
        lane: (S, A) int32 lane row of a vehicle, -1 for pedestrians, parked vehicles and inactive slots.
        heading: (S, A) float64 heading (rad) of each body (vehicles' boxes are VEHICLE_LENGTH x VEHICLE_WIDTH
            around `positions`), 0 where inactive.
        is_vehicle: (A,) bool, the slot holds vehicles (moving or parked); False for pedestrians.
        start_time: simulation time (s) of the first recorded step.
    """

    positions: np.ndarray
    uid: np.ndarray
    lane: np.ndarray
    heading: np.ndarray
    is_vehicle: np.ndarray
    start_time: float

    @property
    def num_vehicles(self) -> int:
        """Vehicle slots (they come first; pedestrians after)."""
        return int(np.asarray(self.is_vehicle).sum())


def start_traffic(
    net: RoadNetwork, style: CityStyle, cfg: SimConfig, rng: np.random.Generator
) -> tuple[_Traffic, Pedestrians]:
    """The initial vehicles and pedestrians, with no two bodies overlapping: a vehicle on a walker's spot (a
    parked car on a sidewalk's edge, say) is left out."""
    traffic = _Traffic(net, style, cfg, rng)
    peds = Pedestrians(net, style.pedestrians_per_sidewalk, rng, first_uid=10**9)
    traffic.leave_out_overlapping(peds.positions())
    return traffic, peds


def simulate(net: RoadNetwork, style: CityStyle, cfg: SimConfig, rng: np.random.Generator,
             with_holds: bool = False) -> SimRecord | tuple[SimRecord, int]:
    """Run warm-up then record every step (10 Hz) for `cfg.record_s` seconds; with `with_holds` also the
    number of bodies put back to prevent an overlap."""
    traffic, peds = start_traffic(net, style, cfg, rng)
    for _ in range(round(cfg.warmup_s / DT)):
        traffic.step(peds)
    steps = round(cfg.record_s / DT)
    v, q = traffic.slots, peds.count
    positions = np.zeros((steps, v + q, 2))
    uid = np.full((steps, v + q), -1, np.int64)
    lane = np.full((steps, v + q), -1, np.int32)
    heading = np.zeros((steps, v + q))
    start = traffic.time
    for k in range(steps):
        positions[k, :v] = traffic.xy
        positions[k, v:] = peds.positions()
        heading[k, :v] = traffic.heading
        heading[k, v:] = peds.heading()
        uid[k, :v] = traffic.uid
        uid[k, v:] = peds.uid
        lane[k, :v] = traffic.record_lane()
        traffic.step(peds)
    is_vehicle = np.arange(v + q) < v
    record = SimRecord(
        positions=positions, uid=uid, lane=lane, heading=heading, is_vehicle=is_vehicle, start_time=start
    )
    return (record, traffic.holds) if with_holds else record
