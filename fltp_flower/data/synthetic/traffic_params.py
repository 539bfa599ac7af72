"""The traffic simulation's rules in numbers (time step, IDM gap, signal amber, stop and give-way waits, kerb
moves, deadlock and stuck limits) and `SimConfig`, the settings of one run."""

from __future__ import annotations

from dataclasses import dataclass

from fltp_flower.data.synthetic.bodies import VEHICLE_LENGTH

DT = 0.1  # s, Argoverse's 10 Hz
MIN_GAP = 2.0  # IDM s0, m
AMBER = 4.0  # s of amber + all-red at the end of each green phase
STOP_WAIT = 1.5  # s a vehicle stands at a stop sign before it goes
LANE_CHANGE_EVERY = 4  # steps between lane-change decisions (the attempt rate is scaled to match)
ZONE_MARGIN = 0.8  # m kept clear before a conflict zone or crosswalk
KERB_OFFSET = 2.85  # m from the outer lane's centre to a parked car's centre (lane_width / 2 + 1.1)
PARK_RATE = 0.004  # per vehicle-second: a moving vehicle next to a free kerb slot decides to pull in
PULL_OUT_RATE = 1.0 / 400.0  # per parked-vehicle-second
PULL_OUT_S, PULL_OUT_SPEED = 2.5, 2.5  # a pull-out steers into the lane in this many s, creeping at most this fast
PULL_IN_M = 5.0  # a pull-in steers to the kerb over its last this many m
DEADLOCK_S = 20.0  # blocked this long: give-way rules are waived (zone occupancy still holds)
STUCK_S = 90.0  # standing this long without moving at all: the vehicle leaves the simulation
_KEY = 1.0e5  # sort key = lane * _KEY + s (lanes are shorter than this)
HALF = VEHICLE_LENGTH / 2


@dataclass(frozen=True)
class SimConfig:
    """One simulation run. `density` in vehicles per lane-km at start, `inflow` vehicles/s per entry lane,
    `parked_share` of the kerb slots holding a parked car at start."""

    warmup_s: float
    record_s: float
    max_vehicles: int
    density: float
    inflow: float
    inflow_period_s: float = 90.0
    parked_share: float = 0.5
