"""The Flower strategy of the FLTP family: complexity protocol, per-round query phase, selection, training,
validated sample-weighted FedAvg. The selection maths lives in `selectors` (no Flower there); this class only
moves messages (through `messaging`), keeps the client-id <-> node-id map and records every decision in the round
log."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict
from logging import INFO, WARNING
from typing import Any

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, RecordDict
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import FedAvg, Result, Strategy

from fltp_flower import protocol as P
from fltp_flower import report_privacy as RP
from fltp_flower import wire
from fltp_flower.data.complexity import NormConstants
from fltp_flower.recording.mcap_log import RoundLog
from fltp_flower.strategies import aggregators as A
from fltp_flower.strategies import reports as R
from fltp_flower.strategies.aggregate import (
    RunningFedAvg,
    flatten,
    float_arrays,
    update_norm,
    validate_update,
)
from fltp_flower.strategies.messaging import in_flight_limit, send_and_receive
from fltp_flower.strategies.registration import ClientInfo, Registration
from fltp_flower.strategies.selectors import KAPPA, LOSS, NUM_EXAMPLES, BaseSelector
from fltp_flower.strategies.selectors.inclusion import hajek_weights, inclusion

AGGREGATIONS = ("fedavg", "hajek")
HELD_PER_IN_FLIGHT = 4  # in-order phases (training): early replies held per message allowed in flight
RoundHook = Callable[[int, ArrayRecord, "FLTPStrategy"], None]


class TooFewClientsError(RuntimeError):
    """Raised when fewer clients than `min_clients` are left; the ServerApp turns it into a clear message."""


class FLTPStrategy(Registration, FedAvg):
    """Pool-then-select federated training with any `Selector` (SPEC §3–§4)."""

    def __init__(
        self,
        selector: BaseSelector,
        *,
        seed: int,
        train_config: Mapping[str, int | float | str],
        round_log: RoundLog | None = None,
        query_timeout: float = 600.0,
        max_update_norm: float = 0.0,
        min_clients: int = 1,
        wait_for_nodes_s: float = 60.0,
        partition_sizes: Mapping[int, int] | None = None,
        bind_node_keys: bool = False,
        node_ids: Mapping[str, int] | None = None,
        aggregation: str = "fedavg",
        poll_interval: float = 0.1,
        pack_arrays: bool = True,
        max_in_flight: int = 0,
        aggregator: Strategy | None = None,
        dp_secret_noise: bool = False,
        norm: str = "federated",
        report_noise: RP.ReportNoise | None = None,
    ) -> None:
        """`partition_sizes` (client id -> scenes of its manifest partition) when the server knows the
        federation is that manifest: describe then refuses other ids and a K_c above the size.
        `bind_node_keys` (deployment with SuperNode authentication): a client id, once registered from a
        SuperNode public key, is accepted only from that key (docs/threat-model.md).
        `node_ids` (the operator's SuperNode key sha256 -> client id, `identity.load_node_ids`): a node may
        claim only the id its key is listed with (supersedes `bind_node_keys`).
        `aggregation`: "fedavg" (weights K_c) or "hajek" (weights K_c / π_c, π_c the probability that the
        round's rule selects c; recorded in the round log; docs/experiments.md).
        `poll_interval`: seconds between pulls of replies (Flower's deployment grid waits 3 s).
        `pack_arrays`: send the weights as one Array per dtype (fltp_flower.wire: 3–4 message objects instead
        of one per tensor); False for a ClientApp that reads one Array per tensor. Replies may use either form.
        `max_in_flight`: messages of a phase pushed and not yet answered at a time (`in_flight_limit`).
        `aggregator`: a Message-API Flower strategy (FedProx, FedAdam, FedTrimmedAvg, Krum, a DP wrapper, ...)
        whose `configure_train` / `aggregate_train` combine the selected clients' validated updates
        (`aggregators`); None = the built-in streaming sample-weighted FedAvg.
        `dp_secret_noise`: draw a DP wrapper's noise from the OS's entropy instead of the run seed (a
        deployment's choice: seeded noise is reproducible, and removable by whoever knows the seed).
        `norm`: "federated" (constants combined from the clients' raw min/max) or "public" (`RP.PUBLIC_NORM`; no
        client min/max is asked for or kept). `report_noise`: the clients noise their loss and κ̄_c reports
        (report-epsilon): noisy values are accepted `RP.NOISE_TAIL` scales beyond their range and every report
        is charged to the client on `/fl/round/report-privacy` (docs/threat-model.md §6)."""
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
        if aggregator is not None:
            A.inner(aggregator)  # a FedAvg-family strategy, possibly inside DP wrappers, else ValueError
            problem = A.hajek_problem(aggregator) if aggregation == "hajek" else None
            if problem:
                raise ValueError(f"aggregation 'hajek' cannot be used with this aggregator: {problem}")
        super().__init__(fraction_train=1.0, fraction_evaluate=1.0, min_available_nodes=1, min_train_nodes=1,
                         min_evaluate_nodes=0)
        self.fraction_evaluate = 0.0  # no federated evaluation (set here: FedAvg warns about 0.0 in __init__)
        self.selector = selector
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        self.train_config = dict(train_config)
        self.round_log = round_log
        self.query_timeout = query_timeout
        self.poll_interval = poll_interval
        self.pack_arrays = pack_arrays
        self.max_in_flight = max_in_flight
        self.max_update_norm = max_update_norm
        self.min_clients = min_clients
        self.wait_for_nodes_s = wait_for_nodes_s
        self.partition_sizes = None if partition_sizes is None else {int(c): int(n) for c, n in
                                                                     partition_sizes.items()}
        self.bind_node_keys = bind_node_keys
        self.node_ids = None if node_ids is None else dict(node_ids)
        self.aggregation = aggregation
        self.aggregator = aggregator
        self.dp_secret_noise = dp_secret_noise
        self.clients: dict[int, ClientInfo] = {}
        self.norm_mode = RP.norm_mode(norm)
        self.norm: NormConstants | None = RP.PUBLIC_NORM if self.norm_mode == "public" else None
        self.report_noise = report_noise
        self.privacy = None if report_noise is None else RP.PrivacyLedger(report_noise)
        self.start_round = 1  # > 1 when resuming
        self.last_rules: dict[int, str] = {}  # the latest round's selection: client id -> rule
        self.timing: dict[str, float] = {}  # the latest round's phases in seconds (query_s, select_s, train_s, ...)

    # ---------------------------------------------------------------- messaging
    def _wire(self, arrays: ArrayRecord) -> ArrayRecord:
        """The global weights as sent: packed (one Array per dtype, fltp_flower.wire) unless pack_arrays=False."""
        return wire.pack({k: v.numpy() for k, v in arrays.items()}) if self.pack_arrays else arrays

    def _ask(
        self, grid: Grid, client_nodes: Mapping[int, int], message_type: str, content: RecordDict,
        timeout: float | None, check_id: bool = True,
        prepare: Callable[[int, RecordDict], tuple[str | None, Any]] | None = None, in_order: bool = False,
    ) -> tuple[dict[int, Any], dict[int, str]]:
        """Send `content` to each client's node; replies by client id, and a reason per client that failed
        (an error reply, no reply, or — with `check_id` — a reply without a valid client id or naming
        another client). With `prepare(cid, content) -> (reason or None, value)`, run on each reply as it
        arrives, `ok` holds the values and a reason moves the client to `failed`; with `in_order`, replies are
        taken in client-id order (`send_and_receive`'s `in_order`), and while the number of messages in flight is
        bounded, at most `HELD_PER_IN_FLIGHT` times that many early replies are held."""
        ids = sorted(client_nodes)
        messages = [Message(content, dst_node_id=client_nodes[c], message_type=message_type) for c in ids]
        ok: dict[int, Any] = {}
        failed: dict[int, str] = {}

        def take(index: int, reply: Message) -> None:
            cid = ids[index]
            if reply.has_error():
                failed[cid] = f"{P.ERROR_REPLY} {reply.error.code}: {reply.error.reason}"
                return
            if check_id:
                try:
                    reported = R.reply_client_id(reply.content.metric_records.get("metrics"))
                except R.ReportError as exc:
                    failed[cid] = str(exc)
                    return
                if reported != cid:
                    failed[cid] = f"reply names client {reported}, expected {cid}"
                    return
            if prepare is None:
                ok[cid] = reply.content
                return
            reason, value = prepare(cid, reply.content)
            if reason is None:
                ok[cid] = value
            else:
                failed[cid] = reason

        if messages:
            limit = in_flight_limit(grid, self.max_in_flight)
            held = None if limit is None or not in_order else HELD_PER_IN_FLIGHT * limit
            send_and_receive(grid, messages, take, timeout=timeout, poll_s=self.poll_interval, max_in_flight=limit,
                             in_order=in_order, max_held=held)
        for cid in ids:
            if cid not in ok and cid not in failed:
                failed[cid] = P.NO_REPLY
        return ok, failed

    def _record(self, topic: str, message: dict[str, Any]) -> None:
        if self.round_log is not None:
            self.round_log.log(topic, message)

    def _record_failures(self, server_round: int, phase: str, failed: Mapping[int, str],
                         claimed: Mapping[int, int] | None = None) -> None:
        """Log and record `failed` (id -> reason); `claimed` (id -> the client id its reply claimed) adds
        `claimed_id` where known (describe)."""
        if not failed:
            return
        claimed = claimed or {}
        for cid, reason in sorted(failed.items()):
            log(WARNING, "round %d %s: client %d left out: %s", server_round, phase, cid, reason)
        self._record("/fl/round/failures", {"round": server_round, "phase": phase, "failures": [
            {"id": c, "reason": r, **({"claimed_id": claimed[c]} if c in claimed else {})}
            for c, r in sorted(failed.items())]})

    def static_values(self) -> dict[str, dict[int, float]]:
        return {KAPPA: {c: i.kappa_mean for c, i in self.clients.items()},
                NUM_EXAMPLES: {c: float(i.num_examples) for c, i in self.clients.items()}}

    def run_round(self, grid: Grid, server_round: int, arrays: ArrayRecord) -> ArrayRecord:
        """One round: query phase, selection, training, validated FedAvg. Returns the new global arrays (the
        previous ones when no update was usable)."""
        self.timing = {}
        available = self.register(grid, server_round)
        if len(available) < self.min_clients:
            raise TooFewClientsError(
                f"round {server_round}: {len(available)} client(s) online, at least {self.min_clients} needed")
        values = self.static_values()
        query = self.selector.query(available, values, server_round, self.rng)
        if query is not None:
            content = RecordDict({"arrays": self._wire(arrays), "config": ConfigRecord(
                {P.KEYS: ",".join(query.keys), P.SERVER_ROUND: server_round})})
            nodes = {c: self.clients[c].node_id for c in query.clients}
            start = time.perf_counter()
            ok, failed = self._ask(grid, nodes, P.VALUES, content, self.query_timeout)
            self.timing["query_s"] = time.perf_counter() - start
            bounds = None
            if self.privacy is not None and LOSS in query.keys:
                self.privacy.charge("loss", query.clients)
                bounds = {LOSS: self.privacy.noise.accepted(*self.privacy.noise.loss_range)}
            for cid, rec in sorted(ok.items()):
                try:
                    got = R.values_reply(rec["metrics"], query.keys, self.clients[cid].num_examples, bounds)
                except R.ReportError as exc:
                    failed[cid] = str(exc)
                    continue
                for key, value in got.items():
                    values.setdefault(key, {})[cid] = value
            self._record_failures(server_round, "query", failed)
        self._record_privacy(server_round, query.clients if query is not None and LOSS in query.keys else ())
        start = time.perf_counter()
        selection = self.selector.select(available, values, server_round, self.rng)
        pi, how = None, ""
        if self.aggregation == "hajek":  # replayed with a generator of its own: self.rng is not touched
            pi, how = inclusion(self.selector, selection, available, values, server_round,
                                seed=self.seed * 1_000_003 + server_round)
        self._record_decision(server_round, available, query.clients if query else (), values, selection, pi, how)
        self.timing["select_s"] = time.perf_counter() - start
        return self._train(grid, server_round, arrays, list(selection.clients), pi)

    def _record_privacy(self, server_round: int, loss_now: Iterable[int] = ()) -> None:
        """The ε each client has spent so far on `/fl/round/report-privacy` (only with report noise)."""
        if self.privacy is not None:
            self._record("/fl/round/report-privacy", self.privacy.record(server_round, self.norm_mode, loss_now))

    def _record_decision(self, server_round: int, available: list[int], queried: Iterable[int],
                         values: Mapping[str, Mapping[int, float]], selection: Any,
                         pi: Mapping[int, float] | None = None, how: str = "") -> None:
        rows = []
        for cid in sorted(set(available) | set(queried)):
            row: dict[str, Any] = {"id": cid}
            for key, per_client in sorted(values.items()):
                if cid in per_client and np.isfinite(per_client[cid]):
                    row[key] = float(per_client[cid])
            rows.append(row)
        self._record("/fl/round/candidates", {"round": server_round, "pool": sorted(available),
                                              "queried": sorted(queried), "values": rows})
        decision: dict[str, Any] = {"round": server_round, "strategy": self.selector.name,
                                    "selected": list(selection.clients),
                                    "rules": [{"id": c, "rule": selection.rule[c]} for c in selection.clients]}
        if pi is not None:
            decision["inclusion"] = [{"id": c, "pi": float(pi[c])} for c in selection.clients]
            decision["inclusion_method"] = how
        self._record("/fl/round/selection", decision)
        self.last_rules = dict(selection.rule)
        log(INFO, "round %d: selected %s", server_round,
            ", ".join(f"{c} ({selection.rule[c]})" for c in selection.clients))

    def _train(self, grid: Grid, server_round: int, arrays: ArrayRecord, selected: list[int],
               pi: Mapping[int, float] | None = None) -> ArrayRecord:
        """Train `selected`, validate their updates, aggregate: weights K_c, or K_c / π_c with `pi` (Hájek).
        With the built-in FedAvg each update is checked and folded into the running mean as its reply is taken
        (in client-id order), so the server holds one accumulator and at most `HELD_PER_IN_FLIGHT` ×
        `max-in-flight` replies, not k1 models. With a Flower `aggregator` the validated updates (float arrays)
        are kept and handed to its `aggregate_train` (under DP with equal weights); integer buffers always
        stay the global model's."""
        cfg = ConfigRecord({**self.train_config, P.SERVER_ROUND: server_round, P.SEED: self.seed})
        nodes = {c: self.clients[c].node_id for c in selected}
        reference = {k: v.numpy() for k, v in arrays.items()}
        float_keys = float_arrays(reference)
        order = sorted(selected)
        counts = [self.clients[c].num_examples for c in order]  # a reply must report the registered K_c
        weights = dict(zip(order, counts if pi is None else hajek_weights(counts, [pi[c] for c in order]),
                           strict=True))
        agg = self.aggregator
        if agg is not None and order:
            try:
                cfg = A.configure(agg, server_round, {k: reference[k] for k in float_keys}, cfg,
                                  [nodes[c] for c in order])
            except ValueError as exc:  # DP accounting calibrated for k1 clients, fewer selected
                raise TooFewClientsError(f"round {server_round}: {exc}") from None
            if A.dp_wrapper(agg) is not None:
                weights = dict.fromkeys(order, 1.0)  # DP: noise calibrated to clip_norm / k1 needs equal weights
        content = RecordDict({"arrays": self._wire(arrays), "config": cfg})
        running = RunningFedAvg(reference, [weights[c] for c in order], float_keys) if agg is None else None
        kept: dict[int, dict[str, np.ndarray]] = {}
        norms: dict[int, float] = {}  # ‖w_c − w‖ of each accepted update, as the server received it

        def prepare(cid: int, rec: RecordDict) -> tuple[str | None, Any]:
            """As the reply is taken: its arrays decoded and checked, then folded into the running FedAvg (or
            kept for the aggregator)."""
            reason, update, scalars = _check_train_reply(rec, reference, self.max_update_norm,
                                                         self.clients[cid].num_examples)
            if reason is None:
                norms[cid] = update_norm(update, reference, float_keys)
                if running is not None:
                    running.add(flatten(update, float_keys), weights[cid])
                else:
                    kept[cid] = {k: update[k] for k in float_keys}
            return reason, (None if reason else scalars)

        start = time.perf_counter()
        ok, failed = self._ask(grid, nodes, P.TRAIN, content, self.query_timeout, prepare=prepare, in_order=True)
        self.timing["train_s"] = time.perf_counter() - start
        start = time.perf_counter()
        results = [{"id": cid, "loss": loss, "num_examples": count, "duration_s": duration, "update_norm": norms[cid]}
                   for cid, (loss, count, duration) in sorted(ok.items())]
        self._record("/fl/round/train", {"round": server_round, "clients": results})
        self._record_failures(server_round, "train", failed)
        self.selector.observe(server_round, {LOSS: {r["id"]: r["loss"] for r in results},
                                             NUM_EXAMPLES: {r["id"]: float(r["num_examples"]) for r in results}})
        new: dict[str, np.ndarray] | None = None
        if results and running is not None:
            new = running.result()
        elif results and agg is not None:
            ids = sorted(kept)
            seed = None if self.dp_secret_noise else \
                int(np.random.SeedSequence([self.seed, server_round, 0xA66]).generate_state(1)[0])
            got = A.aggregate(agg, server_round, [kept[c] for c in ids], [weights[c] for c in ids], seed)
            if got is not None:
                new = {k: (got[k].astype(ref.dtype) if k in got else np.array(ref, copy=True))
                       for k, ref in reference.items()}
            spent = A.privacy_spent(agg)
            if spent is not None:
                self._record("/fl/round/update-privacy", {"round": server_round, **spent})
        self.timing["aggregate_s"] = time.perf_counter() - start  # the train record and the aggregate
        if new is None:
            log(WARNING, "round %d: no usable update; the global model is kept", server_round)
            return arrays
        return ArrayRecord({k: Array(v) for k, v in new.items()})

    # --------------------------------------------------------------- the loop
    def start(  # type: ignore[override]
        self, grid: Grid, initial_arrays: ArrayRecord, num_rounds: int = 3, timeout: float = 3600,
        train_config: ConfigRecord | None = None, evaluate_config: ConfigRecord | None = None,
        evaluate_fn: Callable[[int, ArrayRecord], Any] | None = None, round_end: RoundHook | None = None,
    ) -> Result:
        """Run rounds `start_round..num_rounds`; `round_end(r, arrays, self)` after each (central evaluation,
        checkpoint, log flush). The complexity protocol runs before the first round."""
        result = Result()
        arrays = initial_arrays
        if self.start_round == 1:
            described = A.describe(self.aggregator)
            if described["dp"] != "none":
                described["noise_source"] = "secret" if self.dp_secret_noise else "run seed"
            self._record("/fl/aggregation", {"weighting": self.aggregation, **described})
        self.register(grid, 0)
        if self.start_round == 1:
            self._record_privacy(0)
        if round_end is not None and self.start_round == 1:
            round_end(0, arrays, self)
        for server_round in range(self.start_round, num_rounds + 1):
            log(INFO, "[ROUND %d/%d]", server_round, num_rounds)
            arrays = self.run_round(grid, server_round, arrays)
            result.arrays = arrays
            if round_end is not None:
                round_end(server_round, arrays, self)
        result.arrays = arrays
        return result

    # ------------------------------------------------------------ resume state
    def state_dict(self) -> dict[str, Any]:
        return {"rng": self.rng.bit_generator.state, "selector": self.selector.state_dict(),
                "clients": {c: asdict(i) for c, i in self.clients.items()},
                "norm": None if self.norm is None else self.norm.to_dict(),
                "aggregator": A.state_dict(self.aggregator),
                "privacy": None if self.privacy is None else self.privacy.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.selector.load_state_dict(state["selector"])
        self.clients = {int(c): ClientInfo(**i) for c, i in state["clients"].items()}
        self.norm = None if state["norm"] is None else NormConstants.from_dict(state["norm"])
        A.load_state_dict(self.aggregator, state.get("aggregator", {}))
        if self.privacy is not None:
            self.privacy.load_state_dict(state.get("privacy") or {})


def _check_train_reply(
    rec: RecordDict, reference: Mapping[str, np.ndarray], max_norm: float, num_examples: int | None = None
) -> tuple[str | None, dict[str, np.ndarray], tuple[float, int, float]]:
    """(reason to reject, update arrays, (loss, K_c, duration)) for one train reply; K_c must be
    `num_examples`, the value the client registered with, when given."""
    none = (float("nan"), 0, 0.0)
    if "arrays" not in rec.array_records or "metrics" not in rec.metric_records:
        return "reply lacks 'arrays' or 'metrics'", {}, none
    try:
        scalars = R.train_metrics(rec["metrics"], num_examples)
    except R.ReportError as exc:
        return str(exc), {}, none
    try:
        update = wire.unpack(rec["arrays"])
    except wire.WireError as exc:
        return str(exc), {}, none
    return validate_update(update, reference, max_norm), update, scalars
