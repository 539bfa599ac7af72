"""Physical plausibility of the tracks of a scene just read: bad input, not data, when a track is impossible.

Two checks on every valid observation (shared by the v1 CSV and the AV2 scenario readers):
- a coordinate beyond +-`MAX_ABS_COORDINATE` metres (city frames are a few km across);
- an apparent speed above `MAX_SPEED` m/s between two successive observations of one track: the displacement
  divided by the actual timestamp difference (a track with a gap is judged over the whole gap).

`MAX_SPEED` is not a vehicle's top speed: tracker re-associations in real Argoverse v1.1 logs jump 5-9 m
between observations, and the 46 v1.1 sample CSVs reach 92.9 m/s apparent (27.csv, 8.87 m in 0.0955 s);
150 m/s keeps a 1.6x margin over that while still refusing teleports such as 200 m in 0.1 s (2000 m/s).
Timestamps must be strictly increasing (dt = 0 between two observations has no speed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fltp_flower.data.errors import DataError
from fltp_flower.data.scene import Scene

MAX_ABS_COORDINATE = 1e6  # metres
MAX_SPEED = 150.0  # m/s, displacement / timestamp difference between successive observations of a track


def check_plausible_tracks(path: str | Path, scene: Scene, first_timestep: int | None = None) -> None:
    """Raise `DataError(path, ...)` naming the first implausible track; the scene's tracks are otherwise fine.

    Steps are named by their TIMESTAMP, or by file timestep `first_timestep + step` when that is given.
    """

    def where(step: int) -> str:
        if first_timestep is None:
            return f"TIMESTAMP {float(scene.timestamps[step])!r}"
        return f"timestep {first_timestep + step}"

    stamps = np.asarray(scene.timestamps, np.float64)
    backwards = np.flatnonzero(np.diff(stamps) <= 0.0)
    if backwards.size:
        step = int(backwards[0])
        raise DataError(path, f"timestamps not strictly increasing: {where(step)} then {where(step + 1)}")
    valid = np.asarray(scene.valid, bool)
    positions = np.asarray(scene.positions, np.float64)

    far = valid & (np.abs(positions) > MAX_ABS_COORDINATE).any(axis=-1)
    if far.any():
        track, step = (int(i[0]) for i in np.nonzero(far))
        x, y = positions[track, step].tolist()
        raise DataError(path, f"track {scene.track_ids[track]}: coordinate ({x!r}, {y!r}) at {where(step)} is beyond "
                              f"+-{MAX_ABS_COORDINATE:g} m; {int(far.any(axis=1).sum())} such track(s) in all")

    steps = np.arange(valid.shape[1])
    last = np.maximum.accumulate(np.where(valid, steps, -1), axis=1)  # latest valid step <= t
    previous = np.concatenate([np.full((valid.shape[0], 1), -1), last[:, :-1]], axis=1)
    tracks, later = np.nonzero(valid & (previous >= 0))
    if tracks.size == 0:
        return
    earlier = previous[tracks, later]
    seconds = stamps[later] - stamps[earlier]
    metres = np.hypot(*(positions[tracks, later] - positions[tracks, earlier]).T)
    speed = metres / seconds
    fast = np.flatnonzero(speed > MAX_SPEED)
    if fast.size:
        row = int(fast[0])
        raise DataError(path, f"track {scene.track_ids[tracks[row]]}: moves {metres[row]:.2f} m in {seconds[row]:.4f} s "
                              f"from {where(int(earlier[row]))} to {where(int(later[row]))} ({speed[row]:.0f} m/s, "
                              f"limit {MAX_SPEED:g} m/s); {np.unique(tracks[fast]).size} such track(s) in all")
