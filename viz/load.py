"""Run outputs -> pandas: the MCAP round log (SPEC §7) as tables, and a `.rrd` read back by entity.

A RUN is a run output folder (holding `rounds.mcap`, maybe `recording.rrd`) or the path of a `.mcap`.
Runs "share a config" when their /fl/run config is equal once `seed` and `output-dir` are removed and the app keys
a log lacks are set to their defaults (`run_setting`).
"""

from __future__ import annotations

import json
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import Any

import pandas as pd

from fltp_flower.config import RunConfig
from fltp_flower.data.errors import DataError
from fltp_flower.recording.mcap_log import read_metadata, read_run_log

MCAP_NAME = "rounds.mcap"
RRD_NAME = "recording.rrd"
IGNORED_IN_GROUP = ("seed", "output-dir", "output_dir")
APP_DEFAULTS = {f.name.replace("_", "-"): f.default for f in fields(RunConfig) if f.default is not MISSING}


def run_setting(config: dict[str, Any]) -> dict[str, Any]:
    """A run config as the setting it ran: without IGNORED_IN_GROUP, and with each app key the log lacks at
    its default (APP_DEFAULTS; a log written before the key existed ran what the default does), so that runs of
    one setting logged by older and newer code group together."""
    merged = {**APP_DEFAULTS, **config}
    for key, value in merged.items():  # alpha = 1 and alpha = 1.0 are one setting, as RunConfig parses them
        if isinstance(APP_DEFAULTS.get(key), float) and isinstance(value, int) and not isinstance(value, bool):
            merged[key] = float(value)
    return {k: v for k, v in merged.items() if k not in IGNORED_IN_GROUP}


@dataclass(frozen=True)
class RunPaths:
    folder: Path
    mcap: Path
    rrd: Path | None


def run_paths(run: str | Path) -> RunPaths:
    """The files of a RUN (folder or .mcap); DataError when there is no round log."""
    path = Path(run).expanduser()
    if path.is_dir():
        mcap = path / MCAP_NAME
        if not mcap.exists():
            found = sorted(path.glob("*.mcap"))
            if not found:
                raise DataError(path, f"no {MCAP_NAME} (or other .mcap) in this run folder")
            mcap = found[0]
    elif path.suffix == ".mcap" and path.exists():
        mcap = path
    else:
        raise DataError(path, "not a run folder or an existing .mcap file")
    rrd = mcap.parent / RRD_NAME
    return RunPaths(mcap.parent, mcap, rrd if rrd.exists() else None)


@dataclass
class RunData:
    """One run's round log as tables.

    eval: one row per evaluated round: round + one column per metric ("minADE", "minADE/E", ...).
    train: round, id, loss, num_examples, duration_s, update_norm (‖w_c − w‖; NaN in logs from before it).
    selection: round, id, rule.
    clients: id, num_examples, kappa_mean, city.  config: the /fl/run config (kebab-case keys).
    timing: one row per round with a timing record: round, queries (clients asked for values that round),
    and each logged phase in seconds ("query_s", "train_s", ...; NaN where a round did not log it).
    privacy: round, epsilon, delta: the DP accountant's cumulative ε at δ after each round (empty without DP)."""

    name: str
    paths: RunPaths
    config: dict[str, Any]
    metadata: dict[str, str]
    seed: int
    eval: pd.DataFrame
    train: pd.DataFrame
    selection: pd.DataFrame
    clients: pd.DataFrame
    timing: pd.DataFrame
    privacy: pd.DataFrame

    @property
    def strategy(self) -> str:
        return str(self.config.get("strategy", self.metadata.get("strategy", "?")))

    @property
    def alpha(self) -> float | None:
        value = self.config.get("alpha")
        return None if value is None else float(value)

    @property
    def group(self) -> str:
        """`run_setting` of the config as sorted JSON (runs of one group differ only by seed)."""
        return json.dumps(run_setting(self.config), sort_keys=True, default=str)

    def train_loss(self) -> pd.DataFrame:
        """round, train_loss: the example-weighted mean client loss of each round."""
        t = self.train
        if t.empty:
            return pd.DataFrame({"round": pd.Series(dtype=int), "train_loss": pd.Series(dtype=float)})
        w = t["num_examples"].clip(lower=1).astype(float)
        out = (t["loss"] * w).groupby(t["round"]).sum() / w.groupby(t["round"]).sum()
        return out.rename("train_loss").reset_index()


def _frame(rows: list[dict[str, Any]], columns: list[str]) -> pd.DataFrame:
    return pd.DataFrame(rows, columns=columns) if rows else pd.DataFrame({c: [] for c in columns})


def load_run(run: str | Path) -> RunData:
    """Read a RUN's round log (a torn file gives its complete rounds); DataError naming the file when it is
    not a readable round log (missing, empty, random bytes, cut off before any record, another MCAP)."""
    paths = run_paths(run)
    log = read_run_log(paths.mcap)
    run_msg = log.get("/fl/run") or [{}]
    config = dict(run_msg[0].get("config", {}))
    metadata = read_metadata(paths.mcap)
    seed = int(run_msg[0].get("seed", config.get("seed", metadata.get("seed", 0))))
    evals = [
        {"round": int(m["round"]), **{k: float(v) for k, v in m["metrics"].items()}}
        for m in log.get("/fl/round/eval", [])
    ]
    train = [
        {
            "round": int(m["round"]),
            "id": int(c["id"]),
            "loss": float(c["loss"]),
            "num_examples": int(c["num_examples"]),
            "duration_s": float(c["duration_s"]),
            "update_norm": float(c.get("update_norm", float("nan"))),
        }
        for m in log.get("/fl/round/train", [])
        for c in m["clients"]
    ]
    selection = [
        {"round": int(m["round"]), "id": int(r["id"]), "rule": str(r["rule"])}
        for m in log.get("/fl/round/selection", [])
        for r in m["rules"]
    ]
    clients: dict[int, dict[str, Any]] = {}
    for m in log.get("/fl/clients", []):
        for c in m["clients"]:
            clients[int(c["id"])] = {
                "id": int(c["id"]),
                "num_examples": int(c["num_examples"]),
                "kappa_mean": float(c["kappa_mean"]),
                "city": str(c.get("city", "")),
            }
    queries = {int(m["round"]): len(m.get("queried", [])) for m in log.get("/fl/round/candidates", [])}
    timing = [
        {"round": int(m["round"]), "queries": queries.get(int(m["round"]), 0),
         **{k: float(v) for k, v in m.items() if k != "round"}}
        for m in log.get("/fl/round/timing", [])
    ]
    privacy = [{"round": int(m["round"]), "epsilon": float(m["epsilon"]), "delta": float(m["delta"])}
               for m in log.get("/fl/round/update-privacy", [])]
    eval_df = (
        (pd.DataFrame(evals) if evals else _frame([], ["round"]))
        .drop_duplicates("round", keep="last")
        .sort_values("round")
    )
    name = paths.folder.name if paths.mcap.name == MCAP_NAME else paths.mcap.stem
    return RunData(
        name,
        paths,
        config,
        metadata,
        seed,
        eval_df.reset_index(drop=True),
        _frame(train, ["round", "id", "loss", "num_examples", "duration_s", "update_norm"]),
        _frame(selection, ["round", "id", "rule"]),
        _frame(sorted(clients.values(), key=lambda c: c["id"]), ["id", "num_examples", "kappa_mean", "city"]),
        (pd.DataFrame(timing) if timing else _frame([], ["round", "queries"]))
        .drop_duplicates("round", keep="last").sort_values("round").reset_index(drop=True),
        _frame(privacy, ["round", "epsilon", "delta"]).drop_duplicates("round", keep="last").sort_values("round")
        .reset_index(drop=True),
    )


def metrics_long(runs: list[RunData]) -> pd.DataFrame:
    """All runs' per-round values, long: run, group, strategy, alpha, seed, round, metric, value
    (eval metrics plus "train_loss")."""
    parts = []
    for r in runs:
        wide = r.eval.merge(r.train_loss(), on="round", how="outer")
        long = wide.melt(id_vars="round", var_name="metric", value_name="value").dropna(subset=["value"])
        parts.append(long.assign(run=r.name, group=r.group, strategy=r.strategy, alpha=r.alpha, seed=r.seed))
    cols = ["run", "group", "strategy", "alpha", "seed", "round", "metric", "value"]
    return pd.concat(parts, ignore_index=True)[cols] if parts else pd.DataFrame(columns=cols)


def group_labels(runs: list[RunData]) -> dict[str, str]:
    """A short legend label per group: the strategy, plus the config keys that differ between groups."""
    configs = {r.group: run_setting(r.config) for r in runs}
    keys = sorted({k for c in configs.values() for k in c})
    varying = [
        k
        for k in keys
        if k != "strategy" and len({json.dumps(c.get(k), default=str) for c in configs.values()}) > 1
    ]
    return {
        g: " ".join([str(c.get("strategy", "?"))] + [f"{k}={c.get(k)}" for k in varying])
        for g, c in configs.items()
    }


def read_rrd(path: str | Path) -> dict[str, list[dict[str, Any]]]:
    """Every row of a `.rrd` by entity path, in file order: {"round": int | None (static),
    "<Archetype:field>": value, ...}. Works without datafusion (chunk by chunk), and on a file without
    footer."""
    import rerun as rr

    out: dict[str, list[dict[str, Any]]] = {}
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        table = chunk.to_record_batch().to_pydict()
        table.pop("rerun.controls.RowId", None)
        rounds = table.pop("round", [None] * chunk.num_rows)
        for key in [k for k in table if k in ("log_time", "log_tick")]:
            table.pop(key)
        for i in range(chunk.num_rows):
            out.setdefault(chunk.entity_path, []).append(
                {"round": rounds[i], **{k: v[i] for k, v in table.items()}}
            )
    return out
