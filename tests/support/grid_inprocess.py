"""A Flower `Grid` that delivers each message to the real ClientApp in this process (no SuperLink), for fast tests
of what the strategy does with faulty replies and of what a reply contains. Node `n` runs with
`node_configs[n]`; a handler that raises becomes an error reply, as the SuperNode would send it."""

from __future__ import annotations

import uuid
from collections.abc import Iterable, Mapping
from typing import Any

from flwr.app import Context, Error, Message, RecordDict
from flwr.clientapp import ClientApp
from flwr.proto.node_pb2 import NodeInfo  # pylint: disable=E0611
from flwr.serverapp import Grid
from flwr.supercore.task_identity import TaskIdentity

CLIENT_APP_RAISED_EXCEPTION = 2  # flwr.common.constant.ErrorCode


def set_task_identity(run_id: int = 1, node_id: int = 1, task_id: int = 1) -> None:
    """Message() outside a Flower run needs these (flower.md §1)."""
    TaskIdentity.run_id, TaskIdentity.node_id, TaskIdentity.task_id = run_id, node_id, task_id


def wire_bytes(content: RecordDict) -> int:
    """Bytes of the serialized object tree Flower 1.42 sends for a message's content (records and arrays)."""
    total, stack = 0, [content]
    while stack:
        obj = stack.pop()
        total += len(obj.deflate())
        children = obj.children
        stack.extend((children() if callable(children) else children or {}).values())
    return total


class InProcessGrid(Grid):
    """`get_node_ids()` = the nodes not in `offline`; `sent`/`replies` keep every message for inspection.
    `public_keys` (node id -> bytes) is what `get_nodes()` shows as each node's SuperNode key (none by default)."""

    def __init__(self, app: ClientApp, node_configs: Mapping[int, dict[str, Any]],
                 run_config: Mapping[str, Any], run_id: int = 7,
                 public_keys: Mapping[int, bytes] | None = None) -> None:
        self.app = app
        self.run_id = run_id
        set_task_identity(run_id, 1)  # the server side makes Messages too (node 1 = the SuperLink)
        self.contexts = {n: Context(run_id=run_id, node_id=n, node_config=dict(cfg), state=RecordDict(),
                                    run_config=dict(run_config)) for n, cfg in node_configs.items()}
        self.offline: set[int] = set()
        self.public_keys = dict(public_keys or {})
        self.sent: list[Message] = []
        self.replies: list[Message] = []
        self._pending: dict[str, Message] = {}

    # --- Grid API
    def set_run(self, run: Any) -> None:
        pass

    @property
    def run(self) -> Any:
        return None

    def create_message(self, *args: Any, **kwargs: Any) -> Message:
        raise NotImplementedError

    def get_node_ids(self) -> Iterable[int]:
        return [n for n in self.contexts if n not in self.offline]

    def get_nodes(self) -> Iterable[NodeInfo]:
        return [NodeInfo(node_id=n, public_key=self.public_keys.get(n, b"")) for n in self.get_node_ids()]

    def push_messages(self, messages: Iterable[Message]) -> Iterable[str]:
        ids = []
        for msg in messages:
            msg.metadata.__dict__["_message_id"] = uuid.uuid4().hex  # as the real grids do, in place
            ids.append(msg.metadata.message_id)
            self.sent.append(msg)
            node = msg.metadata.dst_node_id
            if node in self.offline:
                continue  # no reply ever comes
            set_task_identity(self.run_id, node)
            try:
                reply = self.app(msg, self.contexts[node])
            except Exception as exc:  # noqa: BLE001 - what the SuperNode does with a raising ClientApp
                reply = Message(Error(CLIENT_APP_RAISED_EXCEPTION, f"{type(exc)}:<'{exc}'>"), reply_to=msg)
            self.replies.append(reply)
            self._pending[msg.metadata.message_id] = reply
        return ids

    def pull_messages(self, message_ids: Iterable[str]) -> Iterable[Message]:
        return [self._pending.pop(i) for i in message_ids if i in self._pending]

    def send_and_receive(self, messages: Iterable[Message], *, timeout: float | None = None) -> Iterable[Message]:
        return self.pull_messages(list(self.push_messages(messages)))
