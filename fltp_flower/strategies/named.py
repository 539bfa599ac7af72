"""The FLTP strategies as Flower users expect them: one class per selection rule, configured with the paper's
parameters as keyword arguments, started like any Flower strategy::

    strategy = FLTPDR(fraction_train=0.1, nu=15, seed=0)
    result = strategy.start(grid, initial_arrays, num_rounds=250, evaluate_fn=central_eval)

Each class is a thin `FLTPStrategy` that builds its selector (`selectors/`) from fractions of the number of
clients C: k1 = max(1, ⌊f1·C⌋) trained per round, k2 = max(k1, ⌊f2·C⌋) candidates queried (SPEC §4). C is
`num_clients` when given, else the number of clients that answered the complexity protocol before round 1.
The messages a ClientApp must answer are documented in docs/strategies.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from logging import WARNING
from typing import Any, ClassVar

import numpy as np
from flwr.app import ArrayRecord, ConfigRecord, MetricRecord
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import Result

from fltp_flower.config import RunConfig
from fltp_flower.recording.mcap_log import RoundLog
from fltp_flower.strategies import selectors as sel
from fltp_flower.strategies.aggregators import make_aggregator, parse_args
from fltp_flower.strategies.fltp import FLTPStrategy, RoundHook, TooFewClientsError
from fltp_flower.strategies.selectors import (
    BaseSelector,
    Query,
    Selection,
    Values,
    num_candidates,
    num_selected,
)

EvaluateFn = Callable[[int, ArrayRecord], "MetricRecord | None"]


def _check_fraction(name: str, value: float) -> float:
    if not 0.0 < float(value) <= 1.0:
        raise ValueError(f"{name} must lie in (0, 1], got {value}")
    return float(value)


def _check_count(name: str, value: int | None) -> int | None:
    if value is not None and int(value) < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    return None if value is None else int(value)


class _Unbuilt(BaseSelector):
    """Stands in for the selector until C is known (first registration); keeps a resumed state for it."""

    name = "unbuilt"

    def __init__(self) -> None:
        super().__init__(1)
        self.pending_state: Mapping[str, Any] | None = None

    def query(
        self, available: Sequence[int], known: Values, server_round: int, rng: np.random.Generator
    ) -> Query | None:
        raise RuntimeError("the selector is built when the clients have registered (call start())")

    def select(
        self, available: Sequence[int], values: Values, server_round: int, rng: np.random.Generator
    ) -> Selection:
        raise RuntimeError("the selector is built when the clients have registered (call start())")

    def state_dict(self) -> dict[str, Any]:
        return dict(self.pending_state or {})

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.pending_state = dict(state)


class SelectionStrategy(FLTPStrategy):
    """Common base of the named strategies: fractions -> selector, Flower-style `start()`.

    Args:
        fraction_train: f1; k1 = max(1, ⌊f1·C⌋) clients trained per round.
        num_clients: C; None = the clients registered before round 1.
        seed: seeds the strategy's one generator (all random choices) and is sent to clients as `seed`.
        train_config: extra entries of the `config` record sent with every `train` message.
        round_log: the MCAP round log (SPEC §7) to record every decision in; None = only Flower's log.
        query_timeout: seconds to wait for the replies of each exchange.
        max_update_norm: reject updates whose change has an L2 norm above this (0 = no bound).
        min_available_nodes: nodes to wait for (up to `wait_for_nodes_s`) and the fewest clients a round
            runs with (else `TooFewClientsError`).
        wait_for_nodes_s: how long to wait for `min_available_nodes` nodes before each registration.
        options: further `FLTPStrategy` keyword arguments (e.g. the report checks' `partition_sizes`, or
            `aggregator`: a Flower strategy such as `FedAdam(eta=0.01)` that combines the updates).
    """

    strategy_name: ClassVar[str] = ""  # the run config's `strategy` value (SELECTORS key)

    def __init__(
        self,
        *,
        fraction_train: float = 0.1,
        num_clients: int | None = None,
        seed: int = 0,
        train_config: Mapping[str, int | float | str | bool] | None = None,
        round_log: RoundLog | None = None,
        query_timeout: float = 600.0,
        max_update_norm: float = 0.0,
        min_available_nodes: int = 1,
        wait_for_nodes_s: float = 60.0,
        **options: Any,
    ) -> None:
        super().__init__(_Unbuilt(), seed=seed, train_config=dict(train_config or {}), round_log=round_log,
                         query_timeout=query_timeout, max_update_norm=max_update_norm,
                         min_clients=min_available_nodes, wait_for_nodes_s=wait_for_nodes_s, **options)
        self.fraction_train = _check_fraction("fraction_train", fraction_train)
        self.min_available_nodes = int(min_available_nodes)
        self.num_clients = num_clients
        self.train_metrics: dict[int, MetricRecord] = {}  # round -> sample-weighted train loss, examples
        self.selections: dict[int, dict[int, str]] = {}  # round -> selected client id -> rule

    def _finish_init(self) -> None:
        """Build the selector now when C is given (so bad parameters fail at construction)."""
        if self.num_clients is not None:
            self.selector = self.build_selector(int(self.num_clients))

    # ------------------------------------------------------------ the selector
    @property
    def k1(self) -> int | None:
        """Clients trained per round (None until C is known)."""
        return None if isinstance(self.selector, _Unbuilt) else self.selector.k1

    def build_selector(self, num_clients: int) -> BaseSelector:
        """The selection policy for C = `num_clients`."""
        raise NotImplementedError

    def _k1(self, num_clients: int) -> int:
        return num_selected(self.fraction_train, num_clients)

    def register(self, grid: Grid, server_round: int = 0) -> list[int]:
        online = super().register(grid, server_round)
        if isinstance(self.selector, _Unbuilt):
            if not self.clients:
                raise TooFewClientsError("no client completed the describe/complexity protocol")
            pending = self.selector.pending_state
            self.num_clients = len(self.clients)
            self.selector = self.build_selector(self.num_clients)
            if pending is not None:
                self.selector.load_state_dict(pending)
        return online

    # ------------------------------------------------------------------ Flower
    @classmethod
    def config_kwargs(cls, cfg: RunConfig) -> dict[str, Any]:
        """This class's keyword arguments from this app's run config (`[tool.flwr.app.config]`)."""
        return {"fraction_train": cfg.f1}

    @classmethod
    def from_run_config(cls, cfg: RunConfig, num_clients: int, **kwargs: Any) -> SelectionStrategy:
        """The strategy this app's run config describes, for C = `num_clients` (seed from the config;
        `kwargs` = the other constructor arguments)."""
        if "aggregator" not in kwargs:
            kwargs["aggregator"] = make_aggregator(
                cfg.aggregator, parse_args(cfg.aggregator_args), dp=cfg.dp, clip_norm=cfg.dp_clip_norm,
                noise_multiplier=cfg.dp_noise_multiplier, num_selected=num_selected(cfg.f1, num_clients),
                num_clients=num_clients, delta=cfg.dp_delta, max_epsilon=cfg.dp_max_epsilon)
        kwargs.setdefault("dp_secret_noise", cfg.dp_secret_noise)
        return cls(num_clients=num_clients, seed=cfg.seed, **cls.config_kwargs(cfg), **kwargs)

    def _record(self, topic: str, message: dict[str, Any]) -> None:
        super()._record(topic, message)
        if topic == "/fl/round/selection":
            self.selections[int(message["round"])] = {int(x["id"]): str(x["rule"]) for x in message["rules"]}
        elif topic == "/fl/round/train" and message["clients"]:
            total = sum(int(c["num_examples"]) for c in message["clients"])
            loss = sum(float(c["loss"]) * int(c["num_examples"]) for c in message["clients"]) / max(total, 1)
            self.train_metrics[int(message["round"])] = MetricRecord({"loss": loss, "num-examples": total})

    def start(  # type: ignore[override]
        self,
        grid: Grid,
        initial_arrays: ArrayRecord,
        num_rounds: int = 3,
        timeout: float | None = None,
        train_config: ConfigRecord | None = None,
        evaluate_config: ConfigRecord | None = None,
        evaluate_fn: EvaluateFn | None = None,
        round_end: RoundHook | None = None,
    ) -> Result:
        """Run the complexity protocol, then rounds `start_round..num_rounds`, as `Strategy.start` does.

        `timeout` (when given) replaces `query_timeout`; `train_config` is added to the constructor's;
        `evaluate_fn(r, arrays)` runs before round 1 (r = 0) and after every round, its records are in
        `result.evaluate_metrics_serverapp`; `result.train_metrics_clientapp` holds each round's
        sample-weighted train loss. No federated evaluation is sent (`evaluate_config` is ignored).
        `round_end(r, arrays, strategy)` runs after `evaluate_fn`."""
        if timeout is not None:
            self.query_timeout = float(timeout)
        if train_config is not None:
            self.train_config.update(dict(train_config))
        if evaluate_config is not None:
            log(WARNING, "%s sends no federated evaluation; evaluate_config is ignored", type(self).__name__)
        server_metrics: dict[int, MetricRecord] = {}

        def hook(server_round: int, arrays: ArrayRecord, strategy: FLTPStrategy) -> None:
            if evaluate_fn is not None:
                metrics = evaluate_fn(server_round, arrays)
                if metrics is not None:
                    server_metrics[server_round] = metrics
            if round_end is not None:
                round_end(server_round, arrays, strategy)
            elif self.round_log is not None:
                self.round_log.flush()  # the ServerApp's round_end flushes itself

        result = super().start(grid, initial_arrays, num_rounds=num_rounds, round_end=hook)
        result.evaluate_metrics_serverapp.update(server_metrics)
        result.train_metrics_clientapp.update(
            {r: m for r, m in self.train_metrics.items() if self.start_round <= r <= num_rounds})
        return result


# ---------------------------------------------------------------------- FLTP / Random
class FLTP(SelectionStrategy):
    """FLTP: k1 clients uniformly without replacement each round (the Random baseline)."""

    strategy_name = "fltp"

    def __init__(self, *, fraction_train: float = 0.1, **kwargs: Any) -> None:
        super().__init__(fraction_train=fraction_train, **kwargs)
        self._finish_init()

    def build_selector(self, num_clients: int) -> BaseSelector:
        return sel.Random(self._k1(num_clients))


class Random(FLTP):
    """The Random baseline (= FLTP)."""

    strategy_name = "random"


# --------------------------------------------------------------- FLTP-NLL / FLTP-AU
class _PoolThenRank(SelectionStrategy):
    def __init__(self, *, fraction_train: float = 0.1, fraction_query: float = 0.3, **kwargs: Any) -> None:
        super().__init__(fraction_train=fraction_train, **kwargs)
        self.fraction_query = _check_fraction("fraction_query", fraction_query)
        if self.fraction_query < self.fraction_train:
            raise ValueError(f"{type(self).__name__} requires fraction_query >= fraction_train (f2 >= f1), got "
                             f"{fraction_query} < {fraction_train}")
        self._finish_init()

    def _k2(self, num_clients: int) -> int:
        return num_candidates(self.fraction_train, self.fraction_query, num_clients)

    @classmethod
    def config_kwargs(cls, cfg: RunConfig) -> dict[str, Any]:
        return {"fraction_train": cfg.f1, "fraction_query": cfg.f2}


class FLTPNLL(_PoolThenRank):
    """FLTP-NLL (Algorithm 2): round 1 uniform; then k2 uniform candidates report their mean NLL under the
    global model and the k1 with the largest are trained."""

    strategy_name = "fltp-nll"

    def build_selector(self, num_clients: int) -> BaseSelector:
        return sel.FLTP_NLL(self._k1(num_clients), self._k2(num_clients))


class FLTPAU(_PoolThenRank):
    """FLTP-AU (Algorithm 3): round 1 uniform; then k2 uniform candidates report their mean aleatoric
    uncertainty and the k1 closest to the candidates' median are trained."""

    strategy_name = "fltp-au"

    def build_selector(self, num_clients: int) -> BaseSelector:
        return sel.FLTP_AU(self._k1(num_clients), self._k2(num_clients))


# ---------------------------------------------------------- complexity + loss (DR)
class _ComplexityLoss(SelectionStrategy):
    """ν by complexity, k1 - ν by loss; `nu` None = ⌊k1/2⌋ (the paper's best, 15 of 30)."""

    def __init__(self, *, fraction_train: float = 0.1, nu: int | None = None, max_staleness: int | None = None,
                 **kwargs: Any) -> None:
        super().__init__(fraction_train=fraction_train, **kwargs)
        self.nu = _check_count("nu", nu)
        staleness = _check_count("max_staleness", max_staleness)
        self.max_staleness = staleness if staleness else None  # 0 = off, as in the run config
        self._finish_init()

    def _nu(self, k1: int) -> int:
        return k1 // 2 if self.nu is None else self.nu

    @classmethod
    def config_kwargs(cls, cfg: RunConfig) -> dict[str, Any]:
        return {"fraction_train": cfg.f1, "nu": cfg.nu, "max_staleness": cfg.max_staleness}


class FLTPDR(_ComplexityLoss):
    """FLTP-DR, deterministic (Algorithm 4): the ν clients with the largest mean complexity κ̄_c, then the
    k1 - ν with the largest loss under the global model among the rest."""

    strategy_name = "fltp-dr"

    def build_selector(self, num_clients: int) -> BaseSelector:
        k1 = self._k1(num_clients)
        return sel.DRDeterministic(k1, nu=self._nu(k1), max_staleness=self.max_staleness)


class FLTPDRProb(_ComplexityLoss):
    """FLTP-DR, probabilistic: ν drawn with p ∝ max(z(κ̄), 0), then k1 - ν with p ∝ max(z(loss), 0)."""

    strategy_name = "fltp-dr-prob"

    def build_selector(self, num_clients: int) -> BaseSelector:
        k1 = self._k1(num_clients)
        return sel.DRProbabilistic(k1, nu=self._nu(k1), max_staleness=self.max_staleness)


class HighLoss(SelectionStrategy):
    """High Loss baseline (= FLTP-DR with ν = 0): the k1 clients with the largest loss."""

    strategy_name = "high-loss"

    def __init__(self, *, fraction_train: float = 0.1, max_staleness: int | None = None, **kwargs: Any) -> None:
        super().__init__(fraction_train=fraction_train, **kwargs)
        staleness = _check_count("max_staleness", max_staleness)
        self.max_staleness = staleness if staleness else None
        self._finish_init()

    def build_selector(self, num_clients: int) -> BaseSelector:
        return sel.HighLoss(self._k1(num_clients), max_staleness=self.max_staleness)

    @classmethod
    def config_kwargs(cls, cfg: RunConfig) -> dict[str, Any]:
        return {"fraction_train": cfg.f1, "max_staleness": cfg.max_staleness}


class HighRankRandom(SelectionStrategy):
    """High Rank + Random baseline: the ν clients with the largest κ̄_c, the rest uniformly (no query);
    `nu` None = ⌊k1/2⌋."""

    strategy_name = "high-rank-random"

    def __init__(self, *, fraction_train: float = 0.1, nu: int | None = None, **kwargs: Any) -> None:
        super().__init__(fraction_train=fraction_train, **kwargs)
        self.nu = _check_count("nu", nu)
        self._finish_init()

    def build_selector(self, num_clients: int) -> BaseSelector:
        k1 = self._k1(num_clients)
        return sel.HighRankRandom(k1, nu=k1 // 2 if self.nu is None else self.nu)

    @classmethod
    def config_kwargs(cls, cfg: RunConfig) -> dict[str, Any]:
        return {"fraction_train": cfg.f1, "nu": cfg.nu}


# ------------------------------------------------------------- beyond the paper
class PowerOfChoice(SelectionStrategy):
    """Power-of-Choice (pow-d): d = max(1, ⌊fraction_query·C⌋) candidates drawn with p ∝ K_c report their
    loss; the k1 largest are trained (d must be >= k1)."""

    strategy_name = "power-of-choice"

    def __init__(self, *, fraction_train: float = 0.1, fraction_query: float = 0.3, **kwargs: Any) -> None:
        super().__init__(fraction_train=fraction_train, **kwargs)
        self.fraction_query = _check_fraction("fraction_query", fraction_query)
        self._finish_init()

    def build_selector(self, num_clients: int) -> BaseSelector:
        d = max(1, math.floor(self.fraction_query * num_clients + 1e-9))
        return sel.PowerOfChoice(self._k1(num_clients), d=d)

    @classmethod
    def config_kwargs(cls, cfg: RunConfig) -> dict[str, Any]:
        return {"fraction_train": cfg.f1, "fraction_query": cfg.f2}


class Oort(SelectionStrategy):
    """Oort's statistical utility with exploration/exploitation (selectors/oort.py; no query phase)."""

    strategy_name = "oort"

    def __init__(
        self,
        *,
        fraction_train: float = 0.1,
        exploration_factor: float = 0.9,
        exploration_decay: float = 0.98,
        min_exploration: float = 0.3,
        cut_off: float = 0.95,
        staleness_weight: float = 0.1,
        blacklist_num: int | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(fraction_train=fraction_train, **kwargs)
        self.oort_params: dict[str, Any] = {
            "exploration_factor": exploration_factor, "exploration_decay": exploration_decay,
            "min_exploration": min_exploration, "cut_off": cut_off, "staleness_weight": staleness_weight,
            "blacklist_num": blacklist_num}
        sel.OortUtility(1, **self.oort_params)  # fail at construction on bad parameters
        self._finish_init()

    def build_selector(self, num_clients: int) -> BaseSelector:
        return sel.OortUtility(self._k1(num_clients), **self.oort_params)



STRATEGIES: dict[str, type[SelectionStrategy]] = {
    cls.strategy_name: cls
    for cls in (FLTP, Random, FLTPNLL, FLTPAU, FLTPDR, FLTPDRProb, HighLoss, HighRankRandom, PowerOfChoice, Oort)
}


def strategy_class(name: str) -> type[SelectionStrategy]:
    """The strategy class of a run config's `strategy` value (fltp, fltp-dr, ...)."""
    if name not in STRATEGIES:
        raise ValueError(f"unknown strategy {name!r}; choose one of {sorted(STRATEGIES)}")
    return STRATEGIES[name]
