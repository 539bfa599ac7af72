"""The MCAP round log as Rerun time series on the `round` timeline (one viewer for everything).

Entities: /metrics/val/<m> and /metrics/val/<stratum>/<m> (as in the run's recording.rrd), /train/loss (the
example-weighted mean), /train/clients/<id>/loss, /candidates/<value name>/<id>, /selection/count/<rule>,
/selection/text (markdown).
"""

from __future__ import annotations

from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from fltp_flower.data.files import atomic_path
from fltp_flower.recording.mcap_log import read_log
from fltp_flower.recording.rerun_blueprint import (
    SELECTION_COUNTS,
    SELECTION_TEXT,
    metric_path,
    safe_name,
    selection_markdown,
)
from fltp_flower.recording.rerun_log import APPLICATION_ID
from viz.load import load_run


def _blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Grid(
            rrb.TimeSeriesView(
                name="val minADE / minFDE",
                origin="/metrics/val",
                contents=[metric_path("minADE"), metric_path("minFDE")],
            ),
            rrb.TimeSeriesView(name="val MR", origin="/metrics/val", contents=[metric_path("MR")]),
            rrb.TimeSeriesView(name="train loss", origin="/train"),
            rrb.TimeSeriesView(name="candidate values", origin="/candidates"),
            rrb.TimeSeriesView(name="selected per rule", origin=SELECTION_COUNTS),
            rrb.TextDocumentView(name="selection", origin=SELECTION_TEXT),
        ),
        rrb.TimePanel(timeline="round", state="collapsed"),
    )


def mcap_to_rrd(run: str | Path, out: str | Path, log_time: bool = False) -> Path:
    """Convert a RUN's round log to `out` (written atomically). Returns `out`."""
    data = load_run(run)
    log = read_log(data.paths.mcap)
    out = Path(out)
    with atomic_path(out, suffix=".rrd") as tmp:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{data.name}-mcap")
        rec.set_log_time_enabled(log_time)
        rec.save(tmp, default_blueprint=_blueprint())
        rec.send_property("run", rr.AnyValues(strategy=data.strategy, seed=data.seed, name=data.name))
        for _, row in data.eval.iterrows():
            rec.set_time("round", sequence=int(row["round"]))
            for name, value in row.drop("round").dropna().items():
                rec.log(metric_path(str(name)), rr.Scalars(float(value)))
        for _, row in data.train_loss().iterrows():
            rec.set_time("round", sequence=int(row["round"]))
            rec.log("/train/loss", rr.Scalars(float(row["train_loss"])))
        for _, row in data.train.iterrows():
            rec.set_time("round", sequence=int(row["round"]))
            rec.log(f"/train/clients/{int(row['id'])}/loss", rr.Scalars(float(row["loss"])))
        for msg in log.get("/fl/round/candidates", []):
            rec.set_time("round", sequence=int(msg["round"]))
            for v in msg.get("values", []):
                rec.log(
                    f"/candidates/{safe_name(msg.get('value_name', 'value'))}/{int(v['id'])}",
                    rr.Scalars(float(v["value"])),
                )
        rules = sorted(set(data.selection["rule"])) if not data.selection.empty else []
        for rnd, sel in data.selection.groupby("round"):
            rec.set_time("round", sequence=int(rnd))
            counts = sel["rule"].value_counts()
            for rule in rules:
                rec.log(f"{SELECTION_COUNTS}/{safe_name(rule)}", rr.Scalars(float(counts.get(rule, 0))))
            markdown = selection_markdown(int(rnd), {int(r.id): str(r.rule) for r in sel.itertuples()})
            rec.log(SELECTION_TEXT, rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN))
        rec.flush()
        rec.disconnect()
    return out
