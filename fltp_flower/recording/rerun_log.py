"""The run's Rerun recording (SPEC §7): a fixed set of validation scenes, the K predicted modes per round.

Coordinates: each scene is kept in its sample's own frame, y-up, metres — the HiVT scene frame (origin = AV
at step 19, x = AV heading) or, for HPNet samples, the city frame translated by the sample's `origin`. The
file stores them with y negated (the 2D view is y-down). Entity paths (docs/recording.md):

    /scenes/<seq>/map/lanes        LineStrips2D, static          lane centerlines
    /scenes/<seq>/agents/history   LineStrips2D, static          other agents' observed tracks
    /scenes/<seq>/agents/position  Points2D, static              their step-19 (last observed) positions
    /scenes/<seq>/target/history   LineStrips2D, static          focal agent, steps 0..19
    /scenes/<seq>/target/gt_future LineStrips2D, static          focal agent, steps 20..49
    /scenes/<seq>/pred/modes       round: LineStrips2D           K modes: step-19 position + 30 steps (K,31,2)
                                          + Points2D             mode end points labelled with p
                                          + AnyValues(probability) the K mode probabilities
    /scenes/<seq>/pred/uncertainty LineStrips2D, round           Laplace-b ellipses at `ellipse_steps`
    /metrics/val/<m>, /metrics/val/<stratum>/<m>   Scalars, round
    /selection/count/<rule> Scalars, /selection/text TextDocument (markdown), round
"""

from __future__ import annotations

import os
import sys
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr

from fltp_flower.data.errors import DataError, check_magic
from fltp_flower.recording.rerun_blueprint import (
    AGENT_COLOR,
    GT_COLOR,
    HISTORY_COLOR,
    LANE_COLOR,
    SELECTION_COUNTS,
    SELECTION_TEXT,
    default_blueprint,
    flip,
    metric_path,
    mode_colors,
    safe_name,
    scene_path,
    selection_markdown,
)
from fltp_flower.recording.rerun_scenes import (
    ELLIPSE_STEPS,
    ellipse_strips,
    pick_scenes,
    scene_view_from_sample,
    target_to_scene,
)

if TYPE_CHECKING:
    from typing import Self

__all__ = [
    "APPLICATION_ID",
    "RerunRecorder",
    "check_recording",
    "compact_rrd",
    "open_run_recorder",
    "pick_scenes",
    "record_round",
    "scene_view_from_sample",
    "target_to_scene",
]

APPLICATION_ID = "fltp-flower"  # of every recording written here (a run's recording.rrd, `fltp viz mcap2rrd`)
RRD_MAGIC_PREFIX = b"RRF"  # an .rrd starts with a FourCC "RRF<encoding version>" ("RRF2" in rerun 0.41)


class RerunRecorder:
    """Writes one run's `.rrd` (file sink): the scenes' static content at construction, then per round the
    predictions, metrics and selection on the `round` timeline. `flush()` once per round (as `record_round`
    does) so a killed run keeps every finished round."""

    def __init__(
        self,
        path: str | Path,
        scenes: Sequence[dict[str, Any]],
        application_id: str = APPLICATION_ID,
        *,
        recording_id: str,
        ellipse_steps: Sequence[int] = ELLIPSE_STEPS,
        log_time: bool = True,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.views = {str(v["seq_id"]): v for v in scenes}
        self.ellipse_steps = tuple(ellipse_steps)
        self._series: set[str] = set()
        self._rules: set[str] = set()
        self._rec = rr.RecordingStream(
            application_id, recording_id=recording_id, batcher_config=rr.ChunkBatcherConfig(flush_tick=5.0)
        )
        self._rec.set_log_time_enabled(log_time)
        self._rec.save(str(self.path), default_blueprint=default_blueprint(list(scenes)))
        for view in scenes:
            self._log_static(view)
        self.flush()

    @property
    def seq_ids(self) -> list[str]:
        return list(self.views)

    def _log_static(self, v: dict[str, Any]) -> None:
        base, log = scene_path(v["seq_id"]), self._rec.log
        log(f"{base}/info", rr.AnyValues(seq_id=v["seq_id"], stratum=v["stratum"]), static=True)
        if v["lanes"]:
            log(
                f"{base}/map/lanes",
                rr.LineStrips2D(
                    [flip(lane) for lane in v["lanes"]], colors=LANE_COLOR, radii=0.12, draw_order=0
                ),
                static=True,
            )
        if v["agent_histories"]:
            log(
                f"{base}/agents/history",
                rr.LineStrips2D(
                    [flip(h) for h in v["agent_histories"]], colors=AGENT_COLOR, radii=0.1, draw_order=2
                ),
                static=True,
            )
            log(
                f"{base}/agents/position",
                rr.Points2D(flip(v["agent_positions"]), colors=AGENT_COLOR, radii=0.7, draw_order=3),
                static=True,
            )
        log(
            f"{base}/target/history",
            rr.LineStrips2D(
                [flip(v["target_history"])],
                colors=HISTORY_COLOR,
                radii=0.25,
                labels=[f"{v['stratum']} {v['seq_id']}"],
                draw_order=5,
            ),
            static=True,
        )
        log(
            f"{base}/target/gt_future",
            rr.LineStrips2D(
                [flip(v["target_future"])], colors=GT_COLOR, radii=0.18, labels=["ground truth"], draw_order=6
            ),
            static=True,
        )

    def log_predictions(
        self, round: int, seq_ids: Sequence[str], loc: np.ndarray, scale: np.ndarray, prob: np.ndarray
    ) -> None:
        """loc, scale (B,K,T,2) and prob (B,K) in each target agent's frame (TargetPrediction's)."""
        loc, scale, prob = (np.asarray(a, np.float64) for a in (loc, scale, prob))
        if (
            loc.ndim != 4
            or scale.shape != loc.shape
            or prob.shape != loc.shape[:2]
            or len(seq_ids) != len(loc)
        ):
            raise ValueError(
                f"shapes loc {loc.shape}, scale {scale.shape}, prob {prob.shape}, {len(seq_ids)} ids"
            )
        self._rec.set_time("round", sequence=int(round))
        k = loc.shape[1]
        colors = mode_colors(k)
        steps = [t for t in self.ellipse_steps if t < loc.shape[2]]
        for b, sid in enumerate(map(str, seq_ids)):
            if sid not in self.views:
                raise KeyError(f"scene {sid!r} is not one of this recording's scenes {self.seq_ids}")
            v, p, base = self.views[sid], prob[b], scene_path(sid)
            origin, heading = v["target_origin"], v["target_heading"]
            world = target_to_scene(loc[b], origin, heading)  # (K,T,2)
            strips = np.concatenate([np.broadcast_to(origin, (k, 1, 2)), world], 1)
            self._rec.log(
                f"{base}/pred/modes",
                rr.LineStrips2D(  # one entity, one chunk per round
                    flip(strips),
                    colors=colors,
                    radii=0.06 + 0.4 * p,
                    labels=[f"mode {j}: p={p[j]:.2f}" for j in range(k)],
                    show_labels=False,
                    class_ids=np.arange(k),
                    draw_order=10,
                ),
                rr.Points2D(
                    flip(world[:, -1]),
                    colors=colors,
                    radii=0.3 + 0.9 * p,
                    labels=[f"{pj:.2f}" for pj in p],
                    show_labels=True,
                    draw_order=11,
                ),
                rr.AnyValues(probability=p.astype(np.float32)),
            )
            if steps:
                centers = world[:, steps].reshape(-1, 2)
                rings = ellipse_strips(centers, scale[b][:, steps].reshape(-1, 2), heading)
                ring_colors = np.concatenate(
                    [np.repeat(colors, len(steps), 0), np.full((k * len(steps), 1), 170, np.uint8)], 1
                )
                self._rec.log(
                    f"{base}/pred/uncertainty",
                    rr.LineStrips2D(flip(rings), colors=ring_colors, radii=0.05, draw_order=8),
                )

    def log_metrics(self, round: int, metrics: Mapping[str, float]) -> None:
        """Validation metrics ("minADE", "minADE/E", ...) as Scalars; non-finite values are skipped."""
        self._rec.set_time("round", sequence=int(round))
        for name, value in metrics.items():
            path = metric_path(name)
            if path not in self._series:
                self._series.add(path)
                self._rec.log(path, rr.SeriesLines(names=str(name), widths=2), static=True)
            if np.isfinite(value):
                self._rec.log(path, rr.Scalars(float(value)))

    def log_selection(self, round: int, rules: Mapping[int, str]) -> None:
        """The round's selection {client id: rule} as a markdown table, and the count per rule (0 for a rule
        seen in an earlier round and unused now)."""
        self._rec.set_time("round", sequence=int(round))
        self._rec.log(SELECTION_TEXT, rr.TextDocument(selection_markdown(round, rules), media_type=rr.MediaType.MARKDOWN))
        counts = Counter(str(rule) for rule in rules.values())
        for rule in sorted(self._rules | set(counts)):
            path = f"{SELECTION_COUNTS}/{safe_name(rule)}"
            if rule not in self._rules:
                self._rules.add(rule)
                self._rec.log(path, rr.SeriesLines(names=rule, widths=2), static=True)
            self._rec.log(path, rr.Scalars(float(counts.get(rule, 0))))

    def flush(self) -> None:
        """Write everything logged so far to the file (blocking)."""
        self._rec.flush()

    def close(self, compact: bool = True) -> None:
        """Flush and close the file; then (by default) compact its per-round chunks (`compact_rrd`)."""
        self._rec.flush()
        self._rec.disconnect()
        if compact:
            compact_rrd(self.path)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def bundled_rerun() -> Path | None:
    """The `rerun` binary shipped in the rerun-sdk wheel (viewer and `rrd` tools), or None when absent."""
    try:
        import rerun_cli
    except ImportError:
        return None
    exe = Path(rerun_cli.__file__).parent / "rerun"
    return exe if exe.exists() else None


def viewer_executable() -> Path | None:
    """The Rerun viewer this Python's environment installed, found without PATH (a `.venv/bin/fltp` run from a
    shell whose venv is not activated): $RERUN_CLI_PATH (the variable rerun-sdk's own `rerun` wrapper reads), the
    binary in the rerun-sdk wheel (`rerun_cli/rerun`, what that wrapper runs), or a `rerun` beside this Python;
    None when none exists. Pass it as `executable_path`: rerun's `spawn` otherwise searches PATH for `rerun`."""
    override = os.environ.get("RERUN_CLI_PATH")
    for candidate in (Path(override) if override else None, bundled_rerun(), Path(sys.executable).parent / "rerun"):
        if candidate is not None and candidate.is_file() and os.access(candidate, os.X_OK):
            return candidate
    return None


def compact_rrd(path: str | Path) -> bool:
    """Merge a finished file's small per-round chunks (`rerun rrd optimize`, ~40 % smaller), replacing the
    file atomically. False (file untouched) when the bundled CLI is missing or fails."""
    import subprocess
    import warnings

    path = Path(path)
    exe = bundled_rerun()
    if exe is None:
        warnings.warn(f"{path}: compaction not run (no rerun binary in the rerun-sdk wheel)", stacklevel=2)
        return False
    tmp = path.with_name(f".{path.name}.compact.rrd")
    try:
        done = subprocess.run(
            [str(exe), "rrd", "optimize", str(path), "-o", str(tmp)],
            capture_output=True,
            check=False,
            timeout=300,
            env={**os.environ, "RERUN_ANALYTICS": "0"},
        )
        if done.returncode == 0 and tmp.exists() and tmp.stat().st_size > 0:
            os.replace(tmp, path)
            return True
        warnings.warn(
            f"{path}: compaction failed, kept as written: {done.stderr.decode()[-300:]}", stacklevel=2
        )
    except OSError as exc:
        warnings.warn(f"{path}: compaction not run ({exc})", stacklevel=2)
    finally:
        tmp.unlink(missing_ok=True)
    return False


def open_run_recorder(
    out_dir: str | Path,
    val_samples: Sequence[Mapping[str, Any]],
    strata: Sequence[str],
    count: int = 6,
    seed: int = 0,
    recording_id: str = "run",
) -> RerunRecorder:
    """`<out_dir>/recording.rrd` for the `count` scenes `pick_scenes` chooses from the validation set."""
    views = [
        scene_view_from_sample(val_samples[i], strata[i])
        for i in pick_scenes(val_samples, strata, count, seed)
    ]
    return RerunRecorder(Path(out_dir) / "recording.rrd", views, recording_id=recording_id)


def record_round(
    recorder: RerunRecorder | None,
    family: Any,
    model: Any,
    val_samples: Sequence[Mapping[str, Any]],
    server_round: int,
    metrics: Mapping[str, float] | None = None,
    rules: Mapping[int, str] | None = None,
) -> None:
    """Predict the recorder's scenes (taken from `val_samples` by seq_id) with `family.predict_target` in eval
    mode under no_grad, log them (and `metrics` / `rules` when given) at `server_round`, then flush."""
    if recorder is None:
        return
    import torch

    from fltp_flower.training import device_of, to_device

    wanted = set(recorder.seq_ids)
    chosen = [dict(s) for s in val_samples if str(s.get("seq_id")) in wanted]
    if chosen:
        was_training = model.training
        model.eval()
        try:
            with torch.no_grad():
                pred = family.predict_target(model, to_device(family.collate(chosen), device_of(model)))
        finally:
            model.train(was_training)
        recorder.log_predictions(
            server_round,
            [str(s["seq_id"]) for s in chosen],
            pred.loc.cpu().numpy(),
            pred.scale.cpu().numpy(),
            pred.prob.cpu().numpy(),
        )
    if metrics:
        recorder.log_metrics(server_round, metrics)
    if rules is not None:
        recorder.log_selection(server_round, rules)
    recorder.flush()


def _unreadable(path: Path, exc: Exception) -> DataError:
    lines = str(exc).replace(f"Failed to read RRD file at {path}: ", "").strip().splitlines()
    return DataError(path, f"truncated or corrupt .rrd recording ({lines[0] if lines else type(exc).__name__})")


def check_recording(path: str | Path) -> int:
    """Read an fltp `.rrd` through (every chunk decoded) before a viewer gets it; returns its chunk count.

    DataError naming the file when it is missing, empty, not an .rrd, truncated or corrupt (a frame cut off, a
    CRC or codec failure), holds no recording (blueprint only), or is another application's recording. A killed
    run's file (complete frames, no footer) passes, as the viewer shows it.
    """
    import warnings

    if not Path(path).exists():
        raise DataError(path, "no such .rrd file")
    path = check_magic(path, RRD_MAGIC_PREFIX, "a Rerun .rrd recording")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a footer-less file (a killed run's) is read with a "legacy" warning
        try:
            reader = rr.chunk.RrdReader(str(path))
            recordings = reader.recordings()
        except (RuntimeError, ValueError, OSError) as exc:
            raise _unreadable(path, exc) from None
        if not recordings:
            raise DataError(path, "no recording in this .rrd (blueprint only)")
        others = sorted({r.application_id for r in recordings} - {APPLICATION_ID})
        if others:
            raise DataError(path, f"not an {APPLICATION_ID} recording (application id {others[0]!r})")
        try:
            return sum(1 for r in recordings for _ in reader.stream(store=r).to_chunks())
        except (RuntimeError, ValueError, OSError) as exc:
            raise _unreadable(path, exc) from None
