"""The complexity protocol of `FLTPStrategy` (SPEC §5): describe every new node, bind it to the client id it
claims (the report checks, `bind-node-keys`, the operator's `node-ids`), agree the normalisation constants and
collect each client's κ̄_c. A mixin: it uses the strategy's `_ask`, `_record_failures` and attributes."""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from logging import INFO

import numpy as np
from flwr.app import ConfigRecord, RecordDict
from flwr.common import log
from flwr.serverapp import Grid

from fltp_flower import protocol as P
from fltp_flower import report_privacy as RP
from fltp_flower.data.complexity import NormConstants
from fltp_flower.strategies import reports as R
from fltp_flower.strategies.identity import key_claim_problem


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
    public_key: str = ""  # sha256 of the SuperNode public key it registered from ("" when the grid shows none)


class Registration:
    """Registration of new nodes (mixed into `FLTPStrategy`)."""

    clients: dict[int, ClientInfo]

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
            self._describe(grid, new_nodes, server_round, online_nodes=nodes)
        online = {info.client_id for info in self.clients.values() if info.node_id in set(nodes)}
        return sorted(online)

    def _describe(self, grid: Grid, node_ids: list[int], server_round: int,
                  online_nodes: Iterable[int] | None = None) -> None:
        content = RecordDict({"config": ConfigRecord({P.SERVER_ROUND: server_round})})
        # Clients are unknown yet: address them by node id (negative placeholders as "client ids").
        placeholder = {-(i + 1): n for i, n in enumerate(node_ids)}
        ok, failed = self._ask(grid, placeholder, P.DESCRIBE, content, check_id=False, timeout=self.query_timeout)
        described: dict[int, R.Description] = {}  # by node id
        claimed: dict[int, int] = {}  # node id -> the client id its reply claims (recorded with a refusal)
        for pid, rec in ok.items():
            metrics = rec.metric_records.get("metrics") or {}
            try:
                described[placeholder[pid]] = R.describe_reply(
                    metrics, rec.config_records.get("config"), self.partition_sizes,
                    public=self.norm if self.norm_mode == "public" else None)
                claimed[placeholder[pid]] = described[placeholder[pid]].client_id
            except R.ReportError as exc:
                failed[pid] = str(exc)
                try:
                    claimed[placeholder[pid]] = R.reply_client_id(metrics)
                except R.ReportError:
                    pass
        # not yet known by client id: these failures are recorded under the Flower node id
        online = set(grid.get_node_ids() if online_nodes is None else online_nodes)
        fresh, refused = self._bind(grid, described, online)
        self._record_failures(server_round, "describe", {**{placeholder[p]: r for p, r in failed.items()},
                                                         **refused}, claimed)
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
        tail = 0.0
        if self.privacy is not None:
            self.privacy.charge("kappa", fresh)
            tail = self.privacy.noise.tail(*RP.KAPPA_RANGE)
        for cid, rec in ok.items():
            info = self.clients[cid]
            try:
                info.kappa_mean = R.kappa_mean(R.metric(rec["metrics"], P.KAPPA_MEAN), self.norm,
                                               info.feature_min, info.feature_max, noise_tail=tail)
            except R.ReportError as exc:
                failed[cid] = str(exc)
        self._record_failures(server_round, "complexity", failed)
        for cid in failed:
            self.clients.pop(cid, None)
        self._record("/fl/clients", {"clients": [
            {"id": c, "num_examples": self.clients[c].num_examples, "kappa_mean": self.clients[c].kappa_mean,
             "city": self.clients[c].city} for c in sorted(fresh) if c in self.clients]})
        log(INFO, "registered clients %s (norm constants fmin=%s fmax=%s)", sorted(c for c in fresh if c in
            self.clients), self.norm.fmin.round(3).tolist(), self.norm.fmax.round(3).tolist())

    def _bind(self, grid: Grid, described: Mapping[int, R.Description], online: set[int]
              ) -> tuple[list[int], dict[int, str]]:
        """Bind each described node to the client id it claims: (new client ids, node id -> why refused). With
        `node_ids` (the operator's key -> id table) a claim is refused first when the node's SuperNode key is not
        in it or is another id's; then (for the claims left) while another online node holds the id, when several
        new nodes claim it at once, with `bind_node_keys` (superseded by `node_ids`) when the id was registered
        from another SuperNode key, and when a returning client's K_c differs from the one it registered with.
        A new client gets a `ClientInfo`."""
        if not described:
            return [], {}
        keys = {int(n.node_id): R.key_fingerprint(bytes(n.public_key)) for n in grid.get_nodes()
                if int(n.node_id) in described}
        claims: dict[int, list[int]] = {}
        refused: dict[int, str] = {}
        for node in sorted(described):
            cid = described[node].client_id
            problem = None if self.node_ids is None else key_claim_problem(self.node_ids, keys.get(node, ""), cid)
            if problem is None:
                claims.setdefault(cid, []).append(node)
            else:
                refused[node] = problem
        fresh: list[int] = []
        for cid, nodes in sorted(claims.items()):
            if len(nodes) > 1:
                for node in nodes:
                    refused[node] = f"claims client id {cid}, as do nodes {[n for n in nodes if n != node]} " \
                                    "at the same time"
                continue
            node, d, key = nodes[0], described[nodes[0]], keys.get(nodes[0], "")
            old = self.clients.get(cid)
            if old is None:
                self.clients[cid] = ClientInfo(cid, node, d.num_examples, d.city, d.feature_min, d.feature_max,
                                               public_key=key)
                fresh.append(cid)
            elif old.node_id in online:
                refused[node] = f"claims client id {cid}, held by online node {old.node_id}"
            elif self.bind_node_keys and self.node_ids is None and old.public_key and key != old.public_key:
                refused[node] = (f"claims client id {cid}, bound to another SuperNode key "
                                 f"(sha256 {old.public_key[:16]}…, this node's {key[:16] or 'none'}…)")
            elif d.num_examples != old.num_examples:
                refused[node] = (f"claims client id {cid} with num-examples {d.num_examples}, registered with "
                                 f"{old.num_examples}")
            else:  # a client that came back on a new node (the old one offline): keep its static values
                log(INFO, "client %d moved from node %d to node %d", cid, old.node_id, node)
                old.node_id, old.public_key = node, key or old.public_key
        return fresh, refused

    # ------------------------------------------------------------------- rounds
