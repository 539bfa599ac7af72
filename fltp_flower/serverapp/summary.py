"""The end-of-run summary the ServerApp prints: per round the validation minADE / minFDE / MR of the global
model beside constant velocity on the same scenes (the round-0 evaluation's `cv/*` keys), who was selected by
which rule, and the commands that open the recording and plot the curves. Built from the round log alone."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

METRICS = ("minADE", "minFDE", "MR")


def _cells(metrics: Mapping[str, float] | None, prefix: str = "") -> list[str]:
    if not metrics or f"{prefix}minADE" not in metrics:
        return ["-"] * len(METRICS)
    return [f"{float(metrics[prefix + k]):.3f}" for k in METRICS]


def _table(rows: Sequence[Sequence[str]]) -> list[str]:
    """Right-aligned columns, the last (text) one left-aligned."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    return ["  ".join([c.rjust(w) for c, w in zip(r[:-1], widths, strict=True)] + [r[-1]]) for r in rows]


def run_summary(log: Mapping[str, Sequence[Mapping[str, Any]]], out: Path) -> str:
    """The summary of a run whose round log is `log` (`read_log`'s result) and whose folder is `out`."""
    run = (log.get("/fl/run") or [{}])[0]
    config = dict(run.get("config", {}))
    evals = {int(m["round"]): m["metrics"] for m in log.get("/fl/round/eval", [])}
    rules = {int(m["round"]): m["rules"] for m in log.get("/fl/round/selection", [])}
    clients = {int(c["id"]) for m in log.get("/fl/clients", []) for c in m["clients"]}
    cv = next((m for _, m in sorted(evals.items()) if "cv/minADE" in m), None)
    init = str(config.get("init", "")) or f"random (seed {run.get('seed', config.get('seed', 0))})"
    rows = [["round", "minADE", "minFDE", "MR", "CV minADE", "CV minFDE", "CV MR", "selected: client rule"]]
    for r in sorted(set(evals) | set(rules)):
        chosen = ", ".join(f"{x['id']} {x['rule']}" for x in rules.get(r, [])) or "-"
        rows.append([str(r), *_cells(evals.get(r)), *_cells(cv, "cv/"), f"start: {init}" if r == 0 else chosen])
    head = (f"[fltp] summary: {config.get('strategy', '?')}, {config.get('model', '?')}, {len(clients)} clients, "
            f"validation minADE / minFDE (m) and miss rate of the global model beside constant velocity (CV) on "
            f"the same {config.get('val-size', '?')} validation scenes")
    lines = [head, *("  " + line for line in _table(rows))]
    last = max((r for r in evals if r > 0), default=None)
    if last is not None and cv is not None:
        model_ade, cv_ade = float(evals[last]["minADE"]), float(cv["cv/minADE"])
        verdict = "beats" if model_ade < cv_ade else "does not beat"
        lines.append(f"[fltp] after round {last} the model {verdict} constant velocity: minADE {model_ade:.3f} m "
                     f"vs {cv_ade:.3f} m, minFDE {float(evals[last]['minFDE']):.3f} m vs "
                     f"{float(cv['cv/minFDE']):.3f} m")
    if last is not None and 0 in evals and all(k in e for e in (evals[0], evals[last]) for k in ("minADE", "minFDE")):
        lines.append(_progress_line(evals[0], evals[last], last))
    lines += _repeat_lines(rules, config)
    lines += [f"[fltp] open the recording: fltp viz open {out}",
              f"[fltp] plot the curves:    fltp viz curves {out} -o {out / 'curves.png'}"]
    return "\n".join(lines)


def _progress_line(first: Mapping[str, float], last: Mapping[str, float], last_round: int) -> str:
    """How the global model moved between round 0 and the last evaluated round."""
    parts = []
    for key in ("minADE", "minFDE"):
        a, b = float(first[key]), float(last[key])
        share = f", {100 * (b - a) / a:+.0f} %" if a else ""
        parts.append(f"{key} {a:.3f} -> {b:.3f} m ({b - a:+.3f}{share})")
    verb = "improved" if float(last["minADE"]) < float(first["minADE"]) else "did not improve"
    return f"[fltp] over rounds 1-{last_round} the global model {verb}: " + ", ".join(parts)


_WHY = {
    "top-complexity": "κ̄_c is reported once and does not change, so the nu = {nu} pick(s) by complexity repeat",
    "top-loss": "its loss under the global model stayed among the largest",
    "top-nll": "its NLL under the global model stayed among the largest of the candidates",
}


def _repeat_lines(rules: Mapping[int, Sequence[Mapping[str, Any]]], config: Mapping[str, Any]) -> list[str]:
    """One line per (rule, client) where the rule chose that client in every round with a selection (>= 2
    rounds), with the reason where the rule explains it."""
    rounds = sorted(rules)
    if len(rounds) < 2:
        return []
    lines = []
    seen: list[str] = [x["rule"] for r in rounds for x in rules[r]]
    for rule in dict.fromkeys(seen):
        per_round = [{int(x["id"]) for x in rules[r] if x["rule"] == rule} for r in rounds]
        for client in sorted(set.intersection(*per_round)):
            why = _WHY.get(rule, "").format(nu=config.get("nu", "?"))
            lines.append(f"[fltp] client {client} was chosen by {rule} in all {len(rounds)} rounds"
                         + (f": {why}" if why else ""))
    return lines
