"""The Flower strategy of the FLTP family: complexity protocol, per-round query phase, selection, training,
validated sample-weighted FedAvg. The selection maths lives in `selectors` (no Flower there); this class only
moves messages, keeps the client-id <-> node-id map and records every decision in the round log."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass
from logging import INFO, WARNING
from typing import Any

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, RecordDict
from flwr.common import log
from flwr.serverapp import Grid
from flwr.serverapp.strategy import FedAvg, Result

from fltp_flower import protocol as P
from fltp_flower.data.complexity import NormConstants
from fltp_flower.recording.mcap_log import RoundLog
from fltp_flower.strategies.aggregate import fedavg, validate_update
from fltp_flower.strategies.selectors import KAPPA, LOSS, NUM_EXAMPLES, BaseSelector

RoundHook = Callable[[int, ArrayRecord, "FLTPStrategy"], None]


class TooFewClientsError(RuntimeError):
    """Raised when fewer clients than `min_clients` are left; the ServerApp turns it into a clear message."""


@dataclass
class ClientInfo:
    """What the server knows of a client (static, from the complexity protocol)."""

    client_id: int
    node_id: int
    num_examples: int
    city: str
    feature_min: list[float]
    feature_max: list[float]
    kappa_mean: float = float("nan")


class FLTPStrategy(FedAvg):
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
    ) -> None:
        super().__init__(fraction_train=1.0, fraction_evaluate=0.0, min_available_nodes=1, min_train_nodes=1,
                         min_evaluate_nodes=0)
        self.selector = selector
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        self.train_config = dict(train_config)
        self.round_log = round_log
        self.query_timeout = query_timeout
        self.max_update_norm = max_update_norm
        self.min_clients = min_clients
        self.wait_for_nodes_s = wait_for_nodes_s
        self.clients: dict[int, ClientInfo] = {}
        self.norm: NormConstants | None = None
        self.start_round = 1  # > 1 when resuming
        self.last_rules: dict[int, str] = {}  # the latest round's selection: client id -> rule

    # ---------------------------------------------------------------- messaging
    def _ask(
        self, grid: Grid, client_nodes: Mapping[int, int], message_type: str, content: RecordDict,
        timeout: float | None, check_id: bool = True,
    ) -> tuple[dict[int, RecordDict], dict[int, str]]:
        """Send `content` to each client's node; replies by client id, and a reason per client that failed
        (an error reply, no reply, or — with `check_id` — a reply that names another client)."""
        ids = sorted(client_nodes)
        messages = [Message(content, dst_node_id=client_nodes[c], message_type=message_type) for c in ids]
        replies = list(grid.send_and_receive(messages, timeout=timeout)) if messages else []
        sent = {m.metadata.message_id: c for m, c in zip(messages, ids, strict=True)}
        ok: dict[int, RecordDict] = {}
        failed: dict[int, str] = {}
        for reply in replies:
            cid = sent.get(reply.metadata.reply_to_message_id)
            if cid is None:
                continue
            if reply.has_error():
                failed[cid] = f"error {reply.error.code}: {reply.error.reason}"
                continue
            metrics = reply.content.metric_records.get("metrics")
            reported = None if metrics is None else metrics.get(P.CLIENT_ID)
            if check_id and reported is not None and int(reported) != cid:
                failed[cid] = f"reply names client {reported}, expected {cid}"
                continue
            ok[cid] = reply.content
        for cid in ids:
            if cid not in ok and cid not in failed:
                failed[cid] = "no reply before the timeout"
        return ok, failed

    def _record(self, topic: str, message: dict[str, Any]) -> None:
        if self.round_log is not None:
            self.round_log.log(topic, message)

    def _record_failures(self, server_round: int, phase: str, failed: Mapping[int, str]) -> None:
        if not failed:
            return
        for cid, reason in sorted(failed.items()):
            log(WARNING, "round %d %s: client %d left out: %s", server_round, phase, cid, reason)
        self._record("/fl/round/failures", {"round": server_round, "phase": phase,
                                            "failures": [{"id": c, "reason": r} for c, r in sorted(failed.items())]})

    # ------------------------------------------------------- complexity protocol
    def _wait_for_nodes(self, grid: Grid) -> list[int]:
        deadline = time.monotonic() + self.wait_for_nodes_s
        while len(nodes := sorted(grid.get_node_ids())) < self.min_clients and time.monotonic() < deadline:
            time.sleep(1.0)
        return nodes

    def register(self, grid: Grid, server_round: int = 0) -> list[int]:
        """Describe + complexity queries for nodes not seen yet (all nodes before round 1; rejoining or new
        nodes later). Returns the client ids currently online."""
        nodes = self._wait_for_nodes(grid)
        known_nodes = {info.node_id: cid for cid, info in self.clients.items()}
        new_nodes = [n for n in nodes if n not in known_nodes]
        if new_nodes:
            self._describe(grid, new_nodes, server_round)
        online = {info.client_id for info in self.clients.values() if info.node_id in set(nodes)}
        return sorted(online)

    def _describe(self, grid: Grid, node_ids: list[int], server_round: int) -> None:
        content = RecordDict({"config": ConfigRecord({P.SERVER_ROUND: server_round})})
        # Clients are unknown yet: address them by node id (negative placeholders as "client ids").
        placeholder = {-(i + 1): n for i, n in enumerate(node_ids)}
        ok, failed = self._ask(grid, placeholder, P.DESCRIBE, content, check_id=False, timeout=self.query_timeout)
        fresh: list[int] = []
        for pid, rec in ok.items():
            m = rec["metrics"]
            cid = int(m[P.CLIENT_ID])
            city = str(rec.config_records["config"][P.CITY]) if "config" in rec.config_records else ""
            old = self.clients.get(cid)
            if old is not None:  # a client that came back on a new node: keep its static values
                old.node_id = placeholder[pid]
                continue
            self.clients[cid] = ClientInfo(cid, placeholder[pid], int(m[P.NUM_EXAMPLES]), city,
                                           list(m[P.FEATURE_MIN]), list(m[P.FEATURE_MAX]))
            fresh.append(cid)
        # not yet known by client id: these failures are recorded under the Flower node id
        self._record_failures(server_round, "describe", {placeholder[p]: r for p, r in failed.items()})
        if not fresh:
            return
        if self.norm is None:
            self.norm = NormConstants.combine([
                NormConstants(np.array(self.clients[c].feature_min), np.array(self.clients[c].feature_max))
                for c in fresh
            ])
        cfg = ConfigRecord({P.FEATURE_MIN: self.norm.fmin.tolist(), P.FEATURE_MAX: self.norm.fmax.tolist(),
                            P.SCALE: self.norm.s})
        ok, failed = self._ask(grid, {c: self.clients[c].node_id for c in fresh}, P.COMPLEXITY,
                               RecordDict({"config": cfg}), timeout=self.query_timeout)
        for cid, rec in ok.items():
            self.clients[cid].kappa_mean = float(rec["metrics"][P.KAPPA_MEAN])
        self._record_failures(server_round, "complexity", failed)
        for cid in failed:
            self.clients.pop(cid, None)
        self._record("/fl/clients", {"clients": [
            {"id": c, "num_examples": self.clients[c].num_examples, "kappa_mean": self.clients[c].kappa_mean,
             "city": self.clients[c].city} for c in sorted(fresh) if c in self.clients]})
        log(INFO, "registered clients %s (norm constants fmin=%s fmax=%s)", sorted(c for c in fresh if c in
            self.clients), self.norm.fmin.round(3).tolist(), self.norm.fmax.round(3).tolist())

    # ------------------------------------------------------------------- rounds
    def static_values(self) -> dict[str, dict[int, float]]:
        return {KAPPA: {c: i.kappa_mean for c, i in self.clients.items()},
                NUM_EXAMPLES: {c: float(i.num_examples) for c, i in self.clients.items()}}

    def run_round(self, grid: Grid, server_round: int, arrays: ArrayRecord) -> ArrayRecord:
        """One round: query phase, selection, training, validated FedAvg. Returns the new global arrays (the
        previous ones when no update was usable)."""
        available = self.register(grid, server_round)
        if len(available) < self.min_clients:
            raise TooFewClientsError(
                f"round {server_round}: {len(available)} client(s) online, at least {self.min_clients} needed")
        values = self.static_values()
        query = self.selector.query(available, values, server_round, self.rng)
        if query is not None:
            content = RecordDict({"arrays": arrays, "config": ConfigRecord(
                {P.KEYS: ",".join(query.keys), P.SERVER_ROUND: server_round})})
            nodes = {c: self.clients[c].node_id for c in query.clients}
            ok, failed = self._ask(grid, nodes, P.VALUES, content, self.query_timeout)
            for cid, rec in ok.items():
                for key in query.keys:
                    values.setdefault(key, {})[cid] = float(rec["metrics"][key])
            self._record_failures(server_round, "query", failed)
        selection = self.selector.select(available, values, server_round, self.rng)
        self._record_decision(server_round, available, query.clients if query else (), values, selection)
        return self._train(grid, server_round, arrays, list(selection.clients))

    def _record_decision(self, server_round: int, available: list[int], queried: Iterable[int],
                         values: Mapping[str, Mapping[int, float]], selection: Any) -> None:
        rows = []
        for cid in sorted(set(available) | set(queried)):
            row: dict[str, Any] = {"id": cid}
            for key, per_client in sorted(values.items()):
                if cid in per_client and np.isfinite(per_client[cid]):
                    row[key] = float(per_client[cid])
            rows.append(row)
        self._record("/fl/round/candidates", {"round": server_round, "pool": sorted(available),
                                              "queried": sorted(queried), "values": rows})
        self._record("/fl/round/selection", {"round": server_round, "strategy": self.selector.name,
                                             "selected": list(selection.clients),
                                             "rules": [{"id": c, "rule": selection.rule[c]} for c in selection.clients]})
        self.last_rules = dict(selection.rule)
        log(INFO, "round %d: selected %s", server_round,
            ", ".join(f"{c} ({selection.rule[c]})" for c in selection.clients))

    def _train(self, grid: Grid, server_round: int, arrays: ArrayRecord, selected: list[int]) -> ArrayRecord:
        cfg = ConfigRecord({**self.train_config, P.SERVER_ROUND: server_round, P.SEED: self.seed})
        content = RecordDict({"arrays": arrays, "config": cfg})
        nodes = {c: self.clients[c].node_id for c in selected}
        ok, failed = self._ask(grid, nodes, P.TRAIN, content, self.query_timeout)
        reference = {k: v.numpy() for k, v in arrays.items()}
        updates, counts, results = [], [], []
        for cid, rec in sorted(ok.items()):
            reason, update = _check_train_reply(rec, reference, self.max_update_norm)
            if reason is not None:
                failed[cid] = reason
                continue
            m = rec["metrics"]
            updates.append(update)
            counts.append(int(m[P.NUM_EXAMPLES]))
            results.append({"id": cid, "loss": float(m[P.LOSS]), "num_examples": int(m[P.NUM_EXAMPLES]),
                            "duration_s": float(m[P.DURATION])})
        self._record("/fl/round/train", {"round": server_round, "clients": results})
        self._record_failures(server_round, "train", failed)
        self.selector.observe(server_round, {LOSS: {r["id"]: r["loss"] for r in results},
                                             NUM_EXAMPLES: {r["id"]: float(r["num_examples"]) for r in results}})
        if not updates:
            log(WARNING, "round %d: no usable update; the global model is kept", server_round)
            return arrays
        return ArrayRecord({k: Array(v) for k, v in fedavg(updates, counts, reference).items()})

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
        self.register(grid, 0)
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
                "norm": None if self.norm is None else self.norm.to_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.selector.load_state_dict(state["selector"])
        self.clients = {int(c): ClientInfo(**i) for c, i in state["clients"].items()}
        self.norm = None if state["norm"] is None else NormConstants.from_dict(state["norm"])


def _check_train_reply(
    rec: RecordDict, reference: Mapping[str, np.ndarray], max_norm: float
) -> tuple[str | None, dict[str, np.ndarray]]:
    """(reason to reject, update arrays) for one train reply."""
    if "arrays" not in rec.array_records or "metrics" not in rec.metric_records:
        return "reply lacks 'arrays' or 'metrics'", {}
    m = rec["metrics"]
    for key in (P.LOSS, P.NUM_EXAMPLES, P.DURATION):
        if key not in m:
            return f"metrics lack {key!r}", {}
    if not np.isfinite(float(m[P.LOSS])):
        return f"non-finite training loss {m[P.LOSS]}", {}
    if int(m[P.NUM_EXAMPLES]) <= 0:
        return f"num-examples is {m[P.NUM_EXAMPLES]}", {}
    update = {k: v.numpy() for k, v in rec["arrays"].items()}
    return validate_update(update, reference, max_norm), update
