"""Fault injection for tests of the server's fault tolerance, driven by node-config keys (never set them on a
real vehicle). A node without a `fault` key behaves normally; the hook then costs one dict lookup.

Node-config keys (`flower-supernode --node-config '... fault="nan-weights" fault-rounds="2,3"'`):
  fault         one of FAULTS, or a comma-separated list: with `fault-rounds` the i-th fault applies in the
                i-th listed round (a single fault applies in every listed round)
  fault-rounds  comma-separated server rounds to inject in (default: every round)
  fault-phase   handler to inject into: "train" (default), "values", "describe", "complexity", "evaluate"
  fault-seconds sleep of the "slow" fault (default 30.0), after the real work, before the reply leaves

Report faults (what a lying client sends; the server must refuse it, docs/threat-model.md): "huge-feature-max"
(speed max 1e13 m/s), "nan-features", "inverted-features" (min and max swapped), "kappa-out-of-range"
(κ̄_c = 1e9), "huge-loss" / "inf-loss" (every reported float value: loss, nll, au, κ̄_c -> 1e12 / +inf),
"wrong-num-examples" (K_c x 1000), "claim-id=N" (the reply names client N).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from flwr.app import Context, Message, MetricRecord

from fltp_flower import protocol as P
from fltp_flower import wire

FAULTS = ("raise", "nan-weights", "inf-weights", "nan-loss", "missing-keys", "extra-keys", "bad-shape",
          "bad-dtype", "huge-update", "slow", "huge-feature-max", "nan-features", "inverted-features",
          "kappa-out-of-range", "huge-loss", "inf-loss", "wrong-num-examples", "claim-id")
VALUE_FAULTS = {"nan-loss": float("nan"), "huge-loss": 1e12, "inf-loss": float("inf")}
REPORT_FAULTS = ("huge-feature-max", "nan-features", "inverted-features", "kappa-out-of-range",
                 "wrong-num-examples", "claim-id")
HUGE_SPEED = 1e13  # m/s, the "huge-feature-max" speed maximum
HUGE_KAPPA = 1e9
WRONG_NUM_EXAMPLES_FACTOR = 1000
PHASES = ("train", "values", "describe", "complexity", "evaluate")
EXTRA_KEY = "injected.extra"
HUGE_FACTOR = 1e3

Handler = Callable[[Message, Context], Message]


class InjectedFault(RuntimeError):
    """The error a "raise" fault throws (the SuperNode turns it into an error reply)."""


@dataclass(frozen=True)
class FaultPlan:
    """Which fault fires in which round of one phase. `by_round` None = `fault` fires in every round."""

    fault: str
    by_round: Mapping[int, str] | None
    phase: str
    seconds: float

    def at(self, phase: str, server_round: int) -> str | None:
        """The fault to inject into `phase` in `server_round`, or None."""
        if phase != self.phase:
            return None
        if self.by_round is None:
            return self.fault
        return self.by_round.get(server_round)


def _csv(value: Any) -> list[str]:
    return [x.strip() for x in str(value).split(",") if x.strip()]


def _name(fault: str) -> str:
    """The fault's name without its argument ("claim-id=3" -> "claim-id")."""
    return fault.split("=", 1)[0]


def _known(fault: str) -> bool:
    name, _, arg = fault.partition("=")
    if name == "claim-id":
        return arg.strip().lstrip("-").isdigit()
    return name in FAULTS and not arg


def fault_plan(node_config: Mapping[str, Any]) -> FaultPlan | None:
    """Parse the fault keys of a node config (None when there is no `fault`). Unknown values -> ValueError."""
    if "fault" not in node_config:
        return None
    faults = _csv(node_config["fault"])
    unknown = [f for f in faults if not _known(f)]
    if not faults or unknown:
        raise ValueError(f"node config fault={node_config['fault']!r}: unknown fault(s) {unknown}; known: {FAULTS}")
    phase = str(node_config.get("fault-phase", "train"))
    if phase not in PHASES:
        raise ValueError(f"node config fault-phase={phase!r}; known: {PHASES}")
    seconds = float(node_config.get("fault-seconds", 30.0))
    if "fault-rounds" not in node_config:
        if len(faults) > 1:
            raise ValueError("several faults need fault-rounds (the i-th fault fires in the i-th round)")
        return FaultPlan(faults[0], None, phase, seconds)
    try:
        rounds = [int(r) for r in _csv(node_config["fault-rounds"])]
    except ValueError as exc:
        raise ValueError(f"node config fault-rounds={node_config['fault-rounds']!r} is not a list of ints") from exc
    if len(faults) == 1:
        faults = faults * len(rounds)
    if len(faults) != len(rounds):
        raise ValueError(f"{len(faults)} faults for {len(rounds)} fault-rounds; give one fault or one per round")
    return FaultPlan(faults[0], dict(zip(rounds, faults, strict=True)), phase, seconds)


def _server_round(msg: Message) -> int:
    configs = msg.content.config_records
    if "config" in configs and P.SERVER_ROUND in configs["config"]:
        return int(configs["config"][P.SERVER_ROUND])  # type: ignore[arg-type]
    return 0


def _first_float_key(arrays: Mapping[str, np.ndarray]) -> str:
    return next(k for k, v in arrays.items() if np.issubdtype(v.dtype, np.floating) and v.size > 0)


def corrupt_arrays(arrays: dict[str, np.ndarray], fault: str) -> dict[str, np.ndarray]:
    """A copy of `arrays` (name -> array, model order) damaged as `fault` says (weight faults only)."""
    out = {k: np.array(v, copy=True) for k, v in arrays.items()}
    key = _first_float_key(out)
    if fault in ("nan-weights", "inf-weights"):
        out[key].reshape(-1)[0] = np.nan if fault == "nan-weights" else np.inf
    elif fault == "missing-keys":
        out.pop(next(reversed(out)))
    elif fault == "extra-keys":
        out[EXTRA_KEY] = np.zeros(3, dtype=np.float32)
    elif fault == "bad-shape":
        out[key] = np.concatenate([out[key].reshape(-1), np.zeros(1, out[key].dtype)])
    elif fault == "bad-dtype":
        out[key] = out[key].astype(np.int32)
    elif fault == "huge-update":
        out = {k: v * HUGE_FACTOR if np.issubdtype(v.dtype, np.floating) else v for k, v in out.items()}
    else:
        raise ValueError(f"{fault!r} is not a weight fault")
    return out


def corrupt_reply(reply: Message, fault: str) -> Message:
    """Apply a content fault to a reply in place (weights or loss); other faults leave it unchanged."""
    if reply.has_error():
        return reply
    content = reply.content
    metrics = content.metric_records.get("metrics")
    if fault in VALUE_FAULTS or _name(fault) in REPORT_FAULTS:
        if metrics is not None:
            corrupt_metrics(metrics, fault)
    elif fault not in ("raise", "slow") and "arrays" in content.array_records:
        sent = content.array_records["arrays"]
        content["arrays"] = wire.pack_like(corrupt_arrays(wire.unpack(sent), fault), sent)
    return reply


def corrupt_metrics(metrics: MetricRecord, fault: str) -> None:
    """Apply a value or report fault to a reply's "metrics" record in place (keys absent from it are left)."""
    if fault in VALUE_FAULTS:  # every float value; the id, K_c, duration and the feature lists stay
        for key in [k for k in metrics if k not in (P.CLIENT_ID, P.NUM_EXAMPLES, P.DURATION)]:
            if isinstance(metrics[key], float):
                metrics[key] = VALUE_FAULTS[fault]
    elif fault == "huge-feature-max" and P.FEATURE_MAX in metrics:
        values = [float(x) for x in metrics[P.FEATURE_MAX]]  # type: ignore[union-attr]
        values[1] = HUGE_SPEED  # [t, v, d, λ]: the speed maximum
        metrics[P.FEATURE_MAX] = values
    elif fault == "nan-features" and P.FEATURE_MIN in metrics:
        metrics[P.FEATURE_MIN] = [float("nan")] * len(metrics[P.FEATURE_MIN])  # type: ignore[arg-type]
    elif fault == "inverted-features" and P.FEATURE_MIN in metrics and P.FEATURE_MAX in metrics:
        metrics[P.FEATURE_MIN], metrics[P.FEATURE_MAX] = metrics[P.FEATURE_MAX], metrics[P.FEATURE_MIN]
    elif fault == "kappa-out-of-range" and P.KAPPA_MEAN in metrics:
        metrics[P.KAPPA_MEAN] = HUGE_KAPPA
    elif fault == "wrong-num-examples" and P.NUM_EXAMPLES in metrics:
        metrics[P.NUM_EXAMPLES] = int(metrics[P.NUM_EXAMPLES]) * WRONG_NUM_EXAMPLES_FACTOR  # type: ignore[arg-type]
    elif _name(fault) == "claim-id":
        metrics[P.CLIENT_ID] = int(fault.partition("=")[2])


def injectable(phase: str) -> Callable[[Handler], Handler]:
    """Decorator for a ClientApp handler: injects this node's planned fault for `phase` (see module doc)."""

    def wrap(handler: Handler) -> Handler:
        @functools.wraps(handler)
        def run(msg: Message, context: Context) -> Message:
            plan = fault_plan(context.node_config)
            fault = None if plan is None else plan.at(phase, _server_round(msg))
            if fault is None:
                return handler(msg, context)
            if fault == "raise":
                raise InjectedFault(f"injected fault 'raise' in {phase} (round {_server_round(msg)})")
            reply = handler(msg, context)
            if fault == "slow":
                time.sleep(plan.seconds)  # type: ignore[union-attr]
            return corrupt_reply(reply, fault)

        return run

    return wrap
