"""Flower's own aggregation under FLTP selection. FLTP decides *who* trains; any Message-API Flower strategy
(`flwr.serverapp.strategy`: FedAvg, FedProx, FedAdam, FedYogi, FedAdagrad, FedAvgM, FedMedian, FedTrimmedAvg,
Krum, MultiKrum, Bulyan, optionally inside a differential-privacy wrapper) decides *how* their updates are
combined: its `configure_train` runs on exactly the selected clients (for its config keys, e.g. FedProx's
`proximal-mu`, and its state, e.g. FedAdam's current weights) and its `aggregate_train` on their validated
replies. The maths is Flower's; this module only builds the strategy from the run config and feeds it.
"""

from __future__ import annotations

import ast
import inspect
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, MessageType, MetricRecord, RecordDict
from flwr.serverapp.strategy import (
    Bulyan,
    DifferentialPrivacyClientSideFixedClipping,
    DifferentialPrivacyServerSideFixedClipping,
    FedAdagrad,
    FedAdam,
    FedAvg,
    FedAvgM,
    FedMedian,
    FedProx,
    FedTrimmedAvg,
    FedYogi,
    Krum,
    MultiKrum,
    Strategy,
)
from flwr.supercore.differential_privacy import compute_stdv
from flwr.supercore.privacy_accounting import NeighboringRelation, PrivacyConfig, SamplingMethod
from flwr.supercore.privacy_accounting.rdp_accountant import RdpAccountant

AGGREGATORS: dict[str, type[FedAvg]] = {
    "fedavg": FedAvg, "fedprox": FedProx, "fedadam": FedAdam, "fedyogi": FedYogi, "fedadagrad": FedAdagrad,
    "fedavgm": FedAvgM, "fedmedian": FedMedian, "fedtrimmedavg": FedTrimmedAvg, "krum": Krum,
    "multikrum": MultiKrum, "bulyan": Bulyan,
}
# Robust rules ignore the sample weights (a median, a trimmed mean) or average a subset they pick (Krum, Bulyan):
# there is no weighted mean for Hájek's K_c / π_c to correct.
UNWEIGHTED = (FedMedian, FedTrimmedAvg, MultiKrum, Bulyan)  # Krum is a MultiKrum
DP_MODES = ("none", "server-fixed", "client-fixed")
_DP_WRAPPERS = (DifferentialPrivacyServerSideFixedClipping, DifferentialPrivacyClientSideFixedClipping)
_STATE = ("m_t", "v_t", "momentum_vector")  # server-optimiser state (FedOpt's moments, FedAvgM's momentum)


def parse_args(text: str) -> dict[str, Any]:
    """`aggregator-args` "beta=0.2,num_malicious_nodes=1" -> {"beta": 0.2, "num_malicious_nodes": 1}
    (Python literals; a bare word stays a string). ValueError naming the bad item."""
    out: dict[str, Any] = {}
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        name, sep, value = item.partition("=")
        if not sep or not name.strip().isidentifier():
            raise ValueError(f"run-config aggregator-args: {item!r} is not name=value")
        try:
            out[name.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            out[name.strip()] = value.strip()
    return out


def inner(strategy: Strategy) -> FedAvg:
    """The aggregating strategy inside any DP wrappers."""
    while isinstance(strategy, _DP_WRAPPERS):
        strategy = strategy.strategy
    if not isinstance(strategy, FedAvg):
        raise TypeError(f"aggregator {type(strategy).__name__} is not a Message-API FedAvg-family strategy "
                         f"(flwr.serverapp.strategy); choose one of {sorted(AGGREGATORS)}")
    return strategy


def dp_wrapper(strategy: Strategy) -> DifferentialPrivacyServerSideFixedClipping | \
        DifferentialPrivacyClientSideFixedClipping | None:
    """The outermost DP wrapper of `strategy`, None without one."""
    return strategy if isinstance(strategy, _DP_WRAPPERS) else None


def make_aggregator(name: str, args: Mapping[str, Any] | None = None, *, dp: str = "none",
                    clip_norm: float = 1.0, noise_multiplier: float = 0.0, num_selected: int = 1,
                    num_clients: int = 1, delta: float = 1e-5, max_epsilon: float = 0.0) -> Strategy | None:
    """The Flower strategy the run config names, None for plain "fedavg" without DP (the built-in streaming
    FedAvg, the same weighted mean). `dp` wraps it in Flower's server- or client-side fixed-clipping DP
    wrapper, calibrated for `num_selected` (k1) clients a round. With noise and an aggregator whose result is
    the plain mean (FedAvg, FedProx) the wrapper gets Flower's RDP accountant in its `no-amplification` mode
    (no credit for sampling: FLTP's selection is not uniform sampling) over the `num_clients` population, at
    `delta`, stopping the run before a release would pass `max_epsilon` (0 = no limit); other aggregators
    transform the noisy inputs non-linearly and get no accountant (`privacy_problem`). ValueError with the
    choices otherwise."""
    if name not in AGGREGATORS:
        raise ValueError(f"unknown aggregator {name!r}; choose one of {sorted(AGGREGATORS)}")
    if dp not in DP_MODES:
        raise ValueError(f"unknown dp {dp!r}; choose one of {DP_MODES}")
    args = dict(args or {})
    if name == "fedavg" and not args and dp == "none":
        return None
    cls = AGGREGATORS[name]
    try:
        strategy: Strategy = cls(**args)
    except TypeError as exc:
        known = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
        raise ValueError(f"aggregator {name}: bad aggregator-args {args} ({exc}); its parameters: {known}") from None
    if dp == "none":
        return strategy
    accountant = None
    if noise_multiplier > 0 and _accountable(strategy):
        accountant = RdpAccountant(PrivacyConfig(
            target_delta=delta, population_size=max(num_clients, num_selected),
            neighboring_relation=NeighboringRelation.ADD_OR_REMOVE_ONE,
            sampling_method=SamplingMethod.NO_AMPLIFICATION, max_epsilon=max_epsilon or None))
    wrapper = (DifferentialPrivacyServerSideFixedClipping if dp == "server-fixed"
               else DifferentialPrivacyClientSideFixedClipping)
    try:
        return wrapper(strategy, noise_multiplier, clip_norm, num_selected, accountant=accountant)
    except ValueError as exc:
        raise ValueError(f"dp {dp}: {exc}") from None


def _accountable(strategy: Strategy) -> bool:
    """Whether the strategy's result is FedAvg's mean (what Flower's accountant requires)."""
    return isinstance(strategy, FedAvg) and type(strategy).aggregate_train is FedAvg.aggregate_train


def privacy_problem(strategy: Strategy | None) -> str | None:
    """Why a DP run has no accounted epsilon, None when it has one (or has no DP)."""
    wrapper = None if strategy is None else dp_wrapper(strategy)
    if wrapper is None or wrapper.accountant is not None:
        return None
    if wrapper.noise_multiplier <= 0:
        return "noise multiplier 0: clipping only, no privacy guarantee"
    return (f"{type(inner(strategy)).__name__} transforms the noisy mean non-linearly (its own aggregation or "
            f"server optimiser), which Flower's accountant does not cover")


def privacy_spent(strategy: Strategy | None) -> dict[str, float | int] | None:
    """The accountant's cumulative (epsilon, delta) and number of releases so far, None without one."""
    wrapper = None if strategy is None else dp_wrapper(strategy)
    if wrapper is None or wrapper.accountant is None:
        return None
    spent = wrapper.accountant.get_privacy_spent()
    return {"epsilon": float(spent.epsilon), "delta": float(spent.delta),
            "releases": int(wrapper.accountant.num_releases)}


def describe(strategy: Strategy | None) -> dict[str, Any]:
    """What the round log records of an aggregator: its class, its scalar parameters, and the DP settings
    (None: the built-in streaming FedAvg)."""
    if strategy is None:
        return {"aggregator": "FedAvg (built-in, streaming)", "params": {}, "dp": "none"}
    agg = inner(strategy)
    params = {k: v for k, v in vars(agg).items() if isinstance(v, int | float | str | bool) and not k.startswith("_")
              and k not in ("fraction_train", "fraction_evaluate", "min_train_nodes", "min_evaluate_nodes",
                            "min_available_nodes", "arrayrecord_key", "configrecord_key")}
    out: dict[str, Any] = {"aggregator": type(agg).__name__, "params": params, "dp": "none"}
    wrapper = dp_wrapper(strategy)
    if wrapper is not None:
        out.update({"dp": "server-fixed" if isinstance(wrapper, DifferentialPrivacyServerSideFixedClipping)
                    else "client-fixed", "clip_norm": float(wrapper.clipping_norm),
                    "noise_multiplier": float(wrapper.noise_multiplier),
                    "num_sampled_clients": int(wrapper.num_sampled_clients),
                    "noise_stdv": compute_stdv(wrapper.noise_multiplier, wrapper.clipping_norm,
                                               wrapper.num_sampled_clients)})
        if wrapper.accountant is not None:
            config = wrapper.accountant.config
            out["accountant"] = {"method": "rdp", "sampling": config.sampling_method.value,
                                 "neighbouring": config.neighboring_relation.value, "delta": config.target_delta,
                                 "population": config.population_size, "max_epsilon": config.max_epsilon or 0.0}
        else:
            out["accountant"] = {"method": "none", "why": privacy_problem(strategy) or ""}
    return out


def hajek_problem(strategy: Strategy | None) -> str | None:
    """Why Hájek weights (K_c / π_c) cannot be used with this aggregator, None when they can."""
    if strategy is None:
        return None
    if dp_wrapper(strategy) is not None:
        return ("differential privacy averages the clipped updates with equal weights (its noise is calibrated "
                "to clip_norm / k1), so there are no K_c weights for Hájek to correct")
    agg = inner(strategy)
    if isinstance(agg, UNWEIGHTED):
        return (f"{type(agg).__name__} does not average with the sample weights (a median, a trimmed mean, or a "
                f"subset it picks), so there is no weighted mean for Hájek's K_c / pi_c to correct")
    return None


class _Selected:
    """The grid as the aggregator's `configure_train` sees it: only the nodes FLTP selected."""

    def __init__(self, node_ids: Sequence[int]) -> None:
        self.node_ids = list(node_ids)

    def get_node_ids(self) -> list[int]:
        return list(self.node_ids)


def configure(strategy: Strategy, server_round: int, arrays: Mapping[str, np.ndarray], config: ConfigRecord,
              node_ids: Sequence[int]) -> ConfigRecord:
    """Run the aggregator's `configure_train` on the selected nodes only (its sampling set to take all of them)
    and return the config it sends: `config` plus its keys (FedProx's `proximal-mu`, client-side DP's
    `clipping_norm`). `arrays` are the global float arrays its state refers to (FedOpt, server-side DP)."""
    agg = inner(strategy)
    agg.fraction_train, agg.min_train_nodes, agg.min_available_nodes = 1.0, 1, 1
    messages = list(strategy.configure_train(server_round, ArrayRecord({k: Array(v) for k, v in arrays.items()}),
                                             config, _Selected(node_ids)))  # type: ignore[arg-type]
    if len(messages) != len(node_ids):
        raise RuntimeError(f"aggregator {type(agg).__name__} configured {len(messages)} of {len(node_ids)} clients")
    return messages[0].content[agg.configrecord_key] if messages else config


def aggregate(strategy: Strategy, server_round: int, updates: Sequence[Mapping[str, np.ndarray]],
              weights: Sequence[float], seed: int | None) -> dict[str, np.ndarray] | None:
    """The aggregator's `aggregate_train` over validated `updates` (float arrays by name) with their `weights`
    (K_c, K_c / π_c, or 1 under DP). Flower's DP noise is drawn from NumPy's global generator: it is seeded
    here with `seed` (a function of the run seed and the round: a reproducible run, but whoever knows the seed
    can remove the noise) or, with None, from the OS's entropy (secret noise), and restored after.
    None when the aggregator produced nothing."""
    agg = inner(strategy)
    replies = []
    for update, weight in zip(updates, weights, strict=True):
        content = RecordDict({agg.arrayrecord_key: ArrayRecord({k: Array(np.asarray(v)) for k, v in update.items()}),
                              "metrics": MetricRecord({agg.weighted_by_key: float(weight)})})
        replies.append(Message(content, dst_node_id=0, message_type=MessageType.TRAIN))
    saved = np.random.get_state()
    np.random.seed(None if seed is None else seed % 2**32)
    try:
        arrays, _ = strategy.aggregate_train(server_round, replies)
    finally:
        np.random.set_state(saved)
    return None if arrays is None else {k: v.numpy() for k, v in arrays.items()}


def state_dict(strategy: Strategy | None) -> dict[str, Any]:
    """The aggregator's server-optimiser state (moments, momentum) and the DP accountant's ledger, for a
    checkpoint."""
    if strategy is None:
        return {}
    agg = inner(strategy)
    out = {k: getattr(agg, k) for k in _STATE if getattr(agg, k, None) is not None}
    wrapper = dp_wrapper(strategy)
    if wrapper is not None and wrapper.accountant is not None:
        out["accountant"] = wrapper.accountant.state_dict()
    return out


def load_state_dict(strategy: Strategy | None, state: Mapping[str, Any]) -> None:
    """Restore what `state_dict` saved (a resumed run goes on with the same moments and privacy ledger)."""
    if strategy is None:
        return
    agg = inner(strategy)
    for key, value in state.items():
        if key in _STATE and hasattr(agg, key):
            setattr(agg, key, value)
    wrapper = dp_wrapper(strategy)
    if wrapper is not None and wrapper.accountant is not None and "accountant" in state:
        wrapper.accountant.load_state_dict(dict(state["accountant"]))
