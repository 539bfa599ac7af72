"""Cut 5 s scenes out of a recorded simulation: pick focal windows, an AV, the tracks in sensor range.

A candidate window is (start step, vehicle slot) where the slot holds one vehicle for all 50 steps. Windows
are drawn per category (left turn, right turn, straight through a junction, other) so a share of scenes turn
or cross junctions; each focal vehicle is used once. Tracks in range of the AV (or near the focal agent) are
kept only for the steps they are in range, so tracks entering or leaving the window are fragments, and some
tracks are cut short further (tracking loss). Positions get temporally correlated noise.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from fltp_flower.data.argoverse_v1 import VectorMap
from fltp_flower.data.scene import NUM_STEPS, LaneMap, Scene
from fltp_flower.data.synthetic.network import TURN_LEFT, TURN_RIGHT, RoadNetwork
from fltp_flower.data.synthetic.traffic import DT, SimRecord

CATEGORIES = ("left", "right", "junction", "other")
AV_RADIUS = 50.0  # m, how far from the focal agent (at step 19) the AV may be
SENSOR_RANGE = 60.0  # m around the AV
FOCAL_RANGE = 30.0  # m around the focal agent (also always tracked)
EPOCH = 315_970_000.0  # s, an Argoverse-like timestamp offset
NOISE_CORRELATION = 0.85
POSITION_DECIMALS = 4  # positions are rounded to 0.1 mm (far below the noise), keeping the CSVs compact  # AR(1) coefficient of the positional noise per step


def track_id(uid: int) -> str:
    """Argoverse-style track id string; uid 0 is the AV's all-zero id."""
    return f"00000000-0000-0000-0000-{uid:012d}"


def candidate_windows(
    record: SimRecord, net: RoadNetwork, num_vehicles: int, stride: int = 5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Windows whose focal slot holds one vehicle for all 50 steps.

    Returns:
        starts (C,) int start steps, slots (C,) int vehicle slots, category (C,) int index into CATEGORIES.
    """
    uid = record.uid[:, :num_vehicles]
    last = uid.shape[0] - NUM_STEPS
    if last < 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    starts = np.arange(0, last + 1, stride)
    full = (uid[starts] >= 0) & (uid[starts + NUM_STEPS - 1] == uid[starts])  # uids are never reused
    st, sl = np.nonzero(full)
    st = starts[st]
    middle = record.lane[st[:, None] + np.arange(15, 40)[None], sl[:, None]]  # (C, 25) lanes mid-window
    turn = net.lanes.turn_direction[middle]
    inter = net.lanes.is_intersection[middle]
    category = np.where(
        (turn == TURN_LEFT).any(1), 0, np.where((turn == TURN_RIGHT).any(1), 1, np.where(inter.any(1), 2, 3))
    )
    return st.astype(np.int64), sl.astype(np.int64), category.astype(np.int64)


class SceneCutter:
    """Assembles scenes from one `SimRecord`; `num_vehicles` slots are vehicles, the rest pedestrians.

    `vector_map` (the city's lanes as a `VectorMap`) selects `Scene.lanes` exactly as `read_sequence_csv`
    does with the same `lane_margin`; with `with_lanes` False scenes get no lanes (for writing CSVs only).
    """

    def __init__(
        self,
        net: RoadNetwork,
        vector_map: VectorMap,
        record: SimRecord,
        num_vehicles: int,
        rng: np.random.Generator,
        time_offset: float,
        lane_margin: float = 100.0,
        with_lanes: bool = True,
    ) -> None:
        self.net, self.vector_map, self.record, self.num_vehicles = net, vector_map, record, num_vehicles
        self.rng, self.time_offset, self.lane_margin = rng, time_offset, lane_margin
        self.with_lanes = with_lanes

    def cut(
        self, n: int, mix: tuple[float, float, float, float], used: set[int], seq_ids: list[int]
    ) -> list[Scene]:
        """Up to n scenes (fewer if the record runs out), drawing categories by `mix`; `used` focal uids
        are skipped and extended. `seq_ids` gives the ids of the scenes in order."""
        starts, slots, category = candidate_windows(self.record, self.net, self.num_vehicles)
        focal_uid = self.record.uid[starts, slots] if starts.shape[0] else np.zeros(0, np.int64)
        order = self.rng.permutation(starts.shape[0])
        pools = [list(order[category[order] == c]) for c in range(len(CATEGORIES))]
        wanted = self.rng.choice(len(CATEGORIES), size=4 * n + 16, p=np.asarray(mix) / np.sum(mix))
        scenes: list[Scene] = []
        draws = iter(wanted)
        while len(scenes) < n and any(pools):
            c = next(draws, None)
            if c is None or not pools[c]:
                c = next(k for k in (3, 2, 1, 0) if pools[k])
            idx = pools[c].pop()
            uid = int(focal_uid[idx])
            if uid in used:
                continue
            scene = self._scene(int(starts[idx]), int(slots[idx]), str(seq_ids[len(scenes)]))
            if scene is not None:
                used.add(uid)
                scenes.append(scene)
        return scenes

    def _scene(self, start: int, focal_slot: int, seq_id: str) -> Scene | None:
        rec, rng, nv = self.record, self.rng, self.num_vehicles
        uid_all = rec.uid[start : start + NUM_STEPS]
        focal_uid = int(uid_all[0, focal_slot])
        full = (uid_all[0, :nv] >= 0) & (uid_all[-1, :nv] == uid_all[0, :nv])
        full[focal_slot] = False
        focal_xy = rec.positions[start + 19, focal_slot]
        near = ((rec.positions[start + 19, :nv] - focal_xy) ** 2).sum(1) < AV_RADIUS**2
        av_choices = np.flatnonzero(full & near)
        if av_choices.shape[0] == 0:
            return None
        av_slot = int(rng.choice(av_choices))
        av_uid = int(uid_all[0, av_slot])
        # coarse pass every 7th step with a margin for motion in between, then the exact test on those
        coarse = rec.positions[start : start + NUM_STEPS : 7]
        reach = SENSOR_RANGE + 25.0
        close = ((coarse - coarse[:, av_slot : av_slot + 1]) ** 2).sum(-1) < reach**2
        agents = np.flatnonzero(close.any(0) & (rec.uid[start : start + NUM_STEPS : 7] >= 0).any(0))
        pos = rec.positions[start : start + NUM_STEPS, agents]  # (T, A', 2)
        uid = uid_all[:, agents]
        av_xy = rec.positions[start : start + NUM_STEPS, av_slot : av_slot + 1]
        focal_track = rec.positions[start : start + NUM_STEPS, focal_slot : focal_slot + 1]
        in_range = (uid >= 0) & (
            (((pos - av_xy) ** 2).sum(-1) < SENSOR_RANGE**2)
            | (((pos - focal_track) ** 2).sum(-1) < FOCAL_RANGE**2)
        )
        steps, cols = np.nonzero(in_range)
        uids = uid[steps, cols]
        others = np.unique(uids[(uids != focal_uid) & (uids != av_uid)])
        track_uids = np.concatenate([[av_uid, focal_uid], others])
        row = np.searchsorted(others, uids) + 2
        row[uids == av_uid], row[uids == focal_uid] = 0, 1
        n_tracks = track_uids.shape[0]
        positions = np.zeros((n_tracks, NUM_STEPS, 2))
        valid = np.zeros((n_tracks, NUM_STEPS), bool)
        positions[row, steps] = pos[steps, cols]
        valid[row, steps] = True
        valid[:2] = True
        positions[0], positions[1] = av_xy[:, 0], focal_track[:, 0]
        self._cut_fragments(valid)
        positions = self._noisy(positions, valid)
        first = valid.argmax(1)
        first[:2] = -1  # AV then AGENT first, the rest by first appearance
        rank = np.lexsort((np.arange(n_tracks), first))
        positions, valid, track_uids = positions[rank], valid[rank], track_uids[rank]
        types = np.full(n_tracks, "OTHERS", dtype=object)
        types[0], types[1] = "AV", "AGENT"
        ids = [track_id(0)] + [track_id(int(u)) for u in track_uids[1:]]
        stamps = np.round(
            EPOCH + self.time_offset + (rec.start_time + (start + np.arange(NUM_STEPS)) * DT), 3
        )
        positions = np.where(valid[..., None], np.round(positions, POSITION_DECIMALS), 0.0)
        lanes = (
            self.vector_map.lanes.subset(self.vector_map.lanes_near(positions[valid], self.lane_margin))
            if self.with_lanes
            else LaneMap.empty()
        )
        return Scene(
            seq_id=seq_id,
            city=self.net.city,
            timestamps=stamps,
            track_ids=np.array(ids),
            object_types=types.astype(str),
            positions=positions,
            valid=valid,
            agent_index=1,
            av_index=0,
            lanes=lanes,
        )

    def _cut_fragments(self, valid: np.ndarray) -> None:
        """Tracking loss: about a fifth of the OTHERS keep only a random contiguous part of their track."""
        n = valid.shape[0]
        cut = np.flatnonzero(self.rng.random(n) < 0.2)
        cut = cut[cut >= 2]
        for r in cut:
            steps = np.flatnonzero(valid[r])
            if steps.shape[0] < 10:
                continue
            length = int(self.rng.integers(5, steps.shape[0]))
            begin = int(self.rng.integers(0, steps.shape[0] - length + 1))
            keep = steps[begin : begin + length]
            valid[r] = False
            valid[r, keep] = True

    def _noisy(self, positions: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Add AR(1) positional noise: sigma ~ U(0.05, 0.2) m per scene for OTHERS, 0.3 x that for the AGENT
        (a well-tracked near object), 0.02 m for the AV (localisation)."""
        n = positions.shape[0]
        sigma = np.full(n, self.rng.uniform(0.05, 0.2))
        sigma[0], sigma[1] = 0.02, sigma[1] * 0.3
        eps = self.rng.normal(size=(n, NUM_STEPS, 2))
        innovation = np.sqrt(1 - NOISE_CORRELATION**2)
        # noise_t = rho noise_{t-1} + sqrt(1 - rho^2) eps_t, started at the stationary noise_0 = eps_0
        noise = lfilter(
            [innovation], [1.0, -NOISE_CORRELATION], eps, axis=1, zi=(1.0 - innovation) * eps[:, :1]
        )[0]
        return positions + noise * sigma[:, None, None] * valid[..., None]
