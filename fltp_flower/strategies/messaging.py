"""Messages between the server and its clients: push a batch and pull the replies (`send_and_receive`, with its
own poll interval, an in-flight limit and in-order hand-over), and how many messages may be in flight at a time
(`in_flight_limit`, from the simulation's Ray CPUs)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from logging import WARNING

from flwr.app import Message
from flwr.common import log
from flwr.serverapp import Grid

from fltp_flower.strategies import reports as R


def send_and_receive(grid: Grid, messages: list[Message], on_reply: Callable[[int, Message], None], *,
                     timeout: float | None, poll_s: float, max_in_flight: int | None = None,
                     in_order: bool = False, max_held: int | None = None) -> None:
    """Push `messages` and pull their replies every `poll_s` until all came or `timeout` s passed (None: no
    limit): `Grid.send_and_receive` with our own poll interval (Flower's deployment grid sleeps 3 s). With
    `max_in_flight`, at most that many are pushed and not yet answered at a time, in their order (the next is
    pushed when a reply comes): Flower's simulation engine scans every stored message for every node each
    0.1 s, so pushing all C at once costs C² per scan. `on_reply(i, reply)` runs for each reply to messages[i]
    as it is pulled (the server's per-reply work overlaps the wait for the others); no reply is kept here once
    handed over. With `in_order`, replies are handed to `on_reply` in message order: one that comes early is
    held until those before it came; with `max_held`, no message is pushed while that many are held, so at most
    that many replies are ever kept. At the timeout the held ones are handed over in order, skipping the
    missing."""
    end = None if timeout is None else time.monotonic() + timeout
    queue = list(enumerate(messages))
    limit = len(queue) if max_in_flight is None else max(1, max_in_flight)
    pending: dict[str, int] = {}  # message id (set by the push) -> index in `messages`
    held: dict[int, Message] = {}  # in_order: answered, waiting for an earlier message's reply
    next_index = 0  # in_order: the next index to hand over
    while queue or pending:
        room = limit - len(pending)
        if max_held is not None:
            room = min(room, max(1, max_held) - len(held))
        if queue and room > 0:
            batch, queue = queue[:room], queue[room:]
            ids = list(grid.push_messages([m for _, m in batch]))
            pending.update(zip(ids, (i for i, _ in batch), strict=True))
        got = list(grid.pull_messages(list(pending)))
        for reply in got:
            index = pending.pop(reply.metadata.reply_to_message_id, None)
            if index is None:
                continue
            if not in_order:
                on_reply(index, reply)
                continue
            held[index] = reply
            while next_index in held:
                on_reply(next_index, held.pop(next_index))
                next_index += 1
        if not (queue or pending) or (end is not None and time.monotonic() >= end):
            break
        if not got or not queue:
            time.sleep(poll_s)
    for index in sorted(held):  # after a timeout: those behind a message that never got a reply
        on_reply(index, held.pop(index))


def in_flight_limit(grid: Grid, max_in_flight: int) -> int | None:
    """Messages in flight at a time: `max_in_flight` when > 0, no limit when < 0; 0 (auto): in Flower's simulation
    2 per CPU of its Ray cluster (its actors run at most one message per CPU; this machine's CPUs before Ray is up),
    no limit in a deployment (SuperNodes work in parallel)."""
    if max_in_flight != 0:
        return max_in_flight if max_in_flight > 0 else None
    return 2 * _simulation_cpus() if R.simulated(grid) else None


def _simulation_cpus() -> int:
    """CPUs of the Ray cluster this process's simulation engine runs on, else of this machine."""
    try:
        import ray

        if ray.is_initialized():
            return int(ray.cluster_resources().get("CPU", 0)) or (os.cpu_count() or 1)
    except Exception as exc:  # noqa: BLE001 - Ray absent or not reachable: this machine's count
        log(WARNING, "Ray cluster CPUs unknown (%s); using this machine's", exc)
    return os.cpu_count() or 1
