"""Fault injection for tests of the server's fault tolerance, driven by node-config keys (never set them on a
real vehicle). A node without a `fault` key behaves normally; the hook then costs a dict lookup or two.

Node-config keys (`flower-supernode --node-config '... fault="nan-weights" fault-rounds="2,3"'`):
  fault         one of FAULTS, or a comma-separated list: with `fault-rounds` the i-th fault applies in the
                i-th listed round (a single fault applies in every listed round)
  fault-rounds  comma-separated server rounds to inject in (default: every round)
  fault-phase   handler to inject into: "train" (default), "values", "describe", "complexity", "evaluate"
  fault-seconds sleep of the "slow" fault (default 30.0), after the real work, before the reply leaves
  fault-scale   s of the poisoning faults (default 1.0)

Report faults (what a lying client sends; the server must refuse it, docs/threat-model.md): "huge-feature-max"
(speed max 1e13 m/s), "nan-features", "inverted-features" (min and max swapped), "kappa-out-of-range"
(κ̄_c = 1e9), "huge-loss" / "inf-loss" (every reported float value: loss, nll, au, κ̄_c -> 1e12 / +inf),
"wrong-num-examples" (K_c x 1000), "claim-id=N" (the reply names client N).

Poisoning faults (train only; g = the global weights sent, t = the honestly trained ones, float arrays only,
integer buffers stay t's): "sign-flip" returns g − s·(t − g), "scale-to-target" returns g + s·(0 − g), i.e.
pulls towards the fixed all-zeros model. The change the server's norm bound sees is s·‖t − g‖ resp. s·‖g‖.
Every reported scalar (loss, K_c) stays honest. In simulation the run-config keys `attack`, `attack-clients`
(client ids) and `attack-scale` make those clients poison every train reply (`attack_plan`).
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
from fltp_flower.strategies.aggregate import float_arrays

FAULTS = ("raise", "nan-weights", "inf-weights", "nan-loss", "missing-keys", "extra-keys", "bad-shape",
          "bad-dtype", "huge-update", "slow", "huge-feature-max", "nan-features", "inverted-features",
          "kappa-out-of-range", "huge-loss", "inf-loss", "wrong-num-examples", "claim-id", "sign-flip",
          "scale-to-target")
POISON_FAULTS = ("sign-flip", "scale-to-target")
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
    scale: float = 1.0  # s of the poisoning faults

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
    if phase != "train" and any(f in POISON_FAULTS for f in faults):
        raise ValueError(f"node config fault={node_config['fault']!r}: {POISON_FAULTS} poison train replies only, "
                         f"not fault-phase={phase!r}")
    seconds = float(node_config.get("fault-seconds", 30.0))
    scale = _scale(node_config.get("fault-scale", 1.0), "node config fault-scale")
    if "fault-rounds" not in node_config:
        if len(faults) > 1:
            raise ValueError("several faults need fault-rounds (the i-th fault fires in the i-th round)")
        return FaultPlan(faults[0], None, phase, seconds, scale)
    try:
        rounds = [int(r) for r in _csv(node_config["fault-rounds"])]
    except ValueError as exc:
        raise ValueError(f"node config fault-rounds={node_config['fault-rounds']!r} is not a list of ints") from exc
    if len(faults) == 1:
        faults = faults * len(rounds)
    if len(faults) != len(rounds):
        raise ValueError(f"{len(faults)} faults for {len(rounds)} fault-rounds; give one fault or one per round")
    return FaultPlan(faults[0], dict(zip(rounds, faults, strict=True)), phase, seconds, scale)


def _scale(value: Any, where: str) -> float:
    try:
        scale = float(value)
    except (TypeError, ValueError):
        scale = float("nan")
    if not np.isfinite(scale):
        raise ValueError(f"{where}={value!r} is not a finite number")
    return scale


@dataclass(frozen=True)
class AttackPlan:
    """A simulated poisoning attack from the run config: `clients` (client ids) poison every train reply."""

    kind: str
    clients: frozenset[int]
    scale: float


def attack_plan(run_config: Mapping[str, Any]) -> AttackPlan | None:
    """Parse the run-config keys `attack`, `attack-clients`, `attack-scale` (None when `attack` is empty).
    A bad value -> ValueError naming the key."""
    kind = str(run_config.get("attack", "")).strip()
    if not kind:
        return None
    if kind not in POISON_FAULTS:
        raise ValueError(f"run-config attack={kind!r}; known: {('', *POISON_FAULTS)}")
    try:
        clients = frozenset(int(c) for c in _csv(run_config.get("attack-clients", "")))
    except ValueError:
        raise ValueError(f"run-config attack-clients={run_config.get('attack-clients')!r} is not a comma-separated "
                         f"list of client ids") from None
    if not clients:
        raise ValueError(f"run-config attack={kind!r} needs attack-clients (comma-separated client ids)")
    return AttackPlan(kind, clients, _scale(run_config.get("attack-scale", 1.0), "run-config attack-scale"))


def _server_round(msg: Message) -> int:
    configs = msg.content.config_records
    if "config" in configs and P.SERVER_ROUND in configs["config"]:
        return int(configs["config"][P.SERVER_ROUND])  # type: ignore[arg-type]
    return 0


def _first_float_key(arrays: Mapping[str, np.ndarray]) -> str:
    return next(k for k in float_arrays(arrays) if arrays[k].size > 0)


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
        floats = set(float_arrays(out))
        out = {k: v * HUGE_FACTOR if k in floats else v for k, v in out.items()}
    else:
        raise ValueError(f"{fault!r} is not a weight fault")
    return out


def poison_arrays(trained: Mapping[str, np.ndarray], sent: Mapping[str, np.ndarray], fault: str,
                  scale: float) -> dict[str, np.ndarray]:
    """The poisoned update of `fault` (module doc) from the trained and the sent global weights, in float64,
    cast back to each array's dtype; non-float arrays are `trained`'s, unchanged."""
    if fault not in POISON_FAULTS:
        raise ValueError(f"{fault!r} is not a poisoning fault; known: {POISON_FAULTS}")
    if set(trained) != set(sent):
        raise ValueError(f"{fault}: trained and global weights have different tensors")
    out: dict[str, np.ndarray] = {}
    floats = set(float_arrays(trained))
    for key, t in trained.items():
        if key not in floats:
            out[key] = np.array(t, copy=True)
            continue
        g = np.asarray(sent[key], dtype=np.float64)
        if fault == "sign-flip":
            out[key] = (g - scale * (t.astype(np.float64) - g)).astype(t.dtype)
        else:  # scale-to-target, target = 0
            out[key] = (g + scale * (0.0 - g)).astype(t.dtype)
    return out


def poison_reply(reply: Message, msg: Message, fault: str, scale: float) -> Message:
    """Replace a train reply's weights (packed or not; only the float tensors) by `poison_arrays` of them and
    the weights `msg` sent, in place; its metrics stay as they are (honest)."""
    if reply.has_error() or "arrays" not in reply.content.array_records:
        return reply
    sent = reply.content.array_records["arrays"]
    poisoned = poison_arrays(wire.unpack(sent), wire.unpack(msg.content["arrays"]), fault, scale)
    reply.content["arrays"] = wire.pack_like(poisoned, sent)
    return reply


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
                reply = handler(msg, context)
                return _simulated_attack(reply, msg, context) if phase == "train" else reply
            if fault == "raise":
                raise InjectedFault(f"injected fault 'raise' in {phase} (round {_server_round(msg)})")
            reply = handler(msg, context)
            if fault == "slow":
                time.sleep(plan.seconds)  # type: ignore[union-attr]
            if fault in POISON_FAULTS:
                return poison_reply(reply, msg, fault, plan.scale)  # type: ignore[union-attr]
            return corrupt_reply(reply, fault)

        return run

    return wrap


def _simulated_attack(reply: Message, msg: Message, context: Context) -> Message:
    """A train reply poisoned as the run config's `attack` says when its client is one of `attack-clients`."""
    attack = attack_plan(context.run_config)
    if attack is None or reply.has_error():
        return reply
    metrics = reply.content.metric_records.get("metrics")
    if metrics is None or int(metrics[P.CLIENT_ID]) not in attack.clients:  # type: ignore[arg-type]
        return reply
    return poison_reply(reply, msg, attack.kind, attack.scale)
