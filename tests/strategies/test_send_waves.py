"""`send_and_receive` with a bound on the messages in flight (simulation: the engine's per-scan cost grows with the
stored messages), against a grid whose replies come one pull after their push, as a SuperLink's do."""

from __future__ import annotations

import random
import uuid
from collections.abc import Iterable

from flwr.app import Message, MetricRecord, RecordDict
from support.grid_inprocess import set_task_identity

from fltp_flower.strategies.messaging import in_flight_limit, send_and_receive


class DelayedGrid:
    """Answers each pushed message at the first pull after the one following its push; nodes in `silent`
    never answer. Records the most messages pushed and unanswered at once and the push order."""

    def __init__(self, silent: Iterable[int] = ()) -> None:
        self.silent = set(silent)
        self.pushed: list[int] = []
        self._waiting: dict[str, Message] = {}
        self._ready: dict[str, Message] = {}
        self.most_in_flight = 0

    def push_messages(self, messages: Iterable[Message]) -> list[str]:
        ids = []
        for msg in messages:
            msg.metadata.__dict__["_message_id"] = uuid.uuid4().hex
            ids.append(msg.metadata.message_id)
            self.pushed.append(msg.metadata.dst_node_id)
            if msg.metadata.dst_node_id not in self.silent:
                self._waiting[msg.metadata.message_id] = msg
        self.most_in_flight = max(self.most_in_flight, len(self._waiting) + len(self._ready))
        return ids

    def pull_messages(self, message_ids: Iterable[str]) -> list[Message]:
        wanted = set(message_ids)
        got = [self._ready.pop(i) for i in list(self._ready) if i in wanted]
        for i, msg in list(self._waiting.items()):  # answered by the next pull
            content = RecordDict({"metrics": MetricRecord({"node": msg.metadata.dst_node_id})})
            self._ready[i] = Message(content, reply_to=msg)
            del self._waiting[i]
        return got


def _replies(grid: DelayedGrid, messages: list[Message], **kwargs: object) -> list[Message]:
    """send_and_receive's replies, in the order it handed them over."""
    got: list[Message] = []
    send_and_receive(grid, messages, lambda i, r: got.append(r), **kwargs)  # type: ignore[arg-type]
    return got


def _messages(n: int) -> list[Message]:
    set_task_identity(run_id=3, node_id=1)
    return [Message(RecordDict(), dst_node_id=100 + i, message_type="query.values") for i in range(n)]


def test_a_bound_keeps_at_most_that_many_in_flight_and_all_replies_come_in_order() -> None:
    grid = DelayedGrid()
    replies = _replies(grid, _messages(10), timeout=10.0, poll_s=0.001, max_in_flight=3)
    assert grid.most_in_flight == 3
    assert grid.pushed == [100 + i for i in range(10)]
    assert sorted(int(r.content["metrics"]["node"]) for r in replies) == [100 + i for i in range(10)]


def test_without_a_bound_all_are_pushed_at_once() -> None:
    grid = DelayedGrid()
    replies = _replies(grid, _messages(10), timeout=10.0, poll_s=0.001)
    assert grid.most_in_flight == 10 and len(replies) == 10


def test_a_node_that_never_answers_holds_one_slot_until_the_timeout() -> None:
    grid = DelayedGrid(silent={101})
    replies = _replies(grid, _messages(6), timeout=0.5, poll_s=0.001, max_in_flight=2)
    assert grid.pushed == [100 + i for i in range(6)]  # the others went on through the one free slot
    assert sorted(int(r.content["metrics"]["node"]) for r in replies) == [100, 102, 103, 104, 105]


def test_auto_limit_is_bounded_in_simulation_and_open_in_a_deployment() -> None:
    class InMemoryGrid(DelayedGrid):  # what reports.simulated() recognises as Flower's simulation grid
        pass

    assert in_flight_limit(DelayedGrid(), 0) is None  # type: ignore[arg-type]
    assert 2 <= in_flight_limit(InMemoryGrid(), 0) <= 2 * 1024  # type: ignore[arg-type,operator]
    assert in_flight_limit(DelayedGrid(), 5) == 5  # type: ignore[arg-type]
    assert in_flight_limit(InMemoryGrid(), -1) is None  # type: ignore[arg-type]


class ShuffledGrid(DelayedGrid):
    """Answers one waiting message per pull, picked at random (seeded): replies come out of order. Records, at each
    push, how many messages were pushed and not yet handed over by the send loop (`handed` is the caller's)."""

    def __init__(self, seed: int, handed: list[int], silent: Iterable[int] = ()) -> None:
        super().__init__(silent)
        self.rng = random.Random(seed)
        self.handed = handed
        self.most_outstanding = 0

    def push_messages(self, messages: Iterable[Message]) -> list[str]:
        ids = super().push_messages(messages)
        self.most_outstanding = max(self.most_outstanding, len(self.pushed) - len(self.handed))
        return ids

    def pull_messages(self, message_ids: Iterable[str]) -> list[Message]:
        wanted = set(message_ids)
        got = [self._ready.pop(i) for i in list(self._ready) if i in wanted]
        if self._waiting:
            i = self.rng.choice(sorted(self._waiting))
            msg = self._waiting.pop(i)
            self._ready[i] = Message(RecordDict({"metrics": MetricRecord({"node": msg.metadata.dst_node_id})}),
                                     reply_to=msg)
        return got


def test_in_order_hands_replies_over_in_message_order_holding_at_most_the_bound() -> None:
    for seed in range(5):
        handed: list[int] = []
        grid = ShuffledGrid(seed, handed)
        send_and_receive(grid, _messages(40), lambda i, r, got=handed: got.append(i),  # type: ignore[arg-type]
                         timeout=10.0, poll_s=0.0, max_in_flight=2, in_order=True, max_held=3)
        assert handed == list(range(40))
        assert grid.most_in_flight <= 2 and grid.most_outstanding <= 2 + 3  # in flight + held early, never more
    handed = []
    grid = ShuffledGrid(0, handed)
    send_and_receive(grid, _messages(40), lambda i, r: handed.append(i),  # type: ignore[arg-type]
                     timeout=10.0, poll_s=0.0, max_in_flight=4)
    assert sorted(handed) == list(range(40)) and handed != list(range(40))  # without it: arrival order


def test_in_order_skips_a_message_that_never_got_a_reply_at_the_timeout() -> None:
    handed: list[int] = []
    grid = ShuffledGrid(1, handed, silent={101})
    send_and_receive(grid, _messages(8), lambda i, r: handed.append(i),  # type: ignore[arg-type]
                     timeout=0.3, poll_s=0.001, max_in_flight=2, in_order=True, max_held=3)
    # 1 never answers: the three behind it are held and no more is pushed until the timeout, then handed over in order
    assert handed == [0, 2, 3, 4] and grid.pushed == [100 + i for i in range(5)]


def test_a_round_that_trains_nobody_keeps_the_global_model() -> None:
    """The running FedAvg of an empty selection (no client online to pick) sends nothing and keeps the model."""
    import numpy as np
    from flwr.app import Array, ArrayRecord

    from fltp_flower.config import RunConfig
    from fltp_flower.serverapp.run import build_selector
    from fltp_flower.strategies.fltp import FLTPStrategy

    cfg = RunConfig.from_flower({"strategy": "fltp"})
    strategy = FLTPStrategy(build_selector(cfg, 4), seed=0, train_config={})
    arrays = ArrayRecord({"w": Array(np.ones((2, 3), np.float32))})
    grid = DelayedGrid()
    assert strategy._train(grid, 1, arrays, []) is arrays  # type: ignore[arg-type]
    assert grid.pushed == []
