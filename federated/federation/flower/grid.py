"""A Flower ``Grid`` that waits for replies with a short poll interval and a bounded window.

Flower 1.42's deployment grid (``HttpGrid.send_and_receive``) sleeps 3 s between pulls,
which adds up to 3 s to every round however fast the vehicles answer (measured here:
~6 s per round with three trivial clients on 127.0.0.1). :class:`PollingGrid` delegates
everything to the grid Flower hands the ServerApp and only replaces that loop, pulling
every ``poll_interval`` seconds until every reply is in or the deadline passes.

The SuperLink answers in a node's place when the node's heartbeats stopped (``Node
Unavailable``: it was killed, its machine is gone); that reply carries the SuperLink as its
sender, and :func:`replying_node` names the node it answers for, from the messages the grid
pushed. Its other answers (a message or reply expired, its TTL being the deadline) stay the
SuperLink's: for the node they mean no reply before the deadline.

``in_flight`` > 0 keeps at most that many messages pushed and unanswered, pushing the next
as replies come in. Flower's simulation engine needs it at fleet scale: every 0.1 s it asks
its in-memory link state for each node's next message, and each ask walks (and re-checks)
every stored message, so V nodes with V messages outstanding cost O(V²) a sweep under one
lock (``vce_api.add_messages_to_queue``, ``InMemoryLinkState.get_message_ins``). With a
window the sweep is O(V·in_flight); its Ray workers run a few nodes at a time anyway.
"""
from __future__ import annotations

import time
from collections.abc import Iterable

from flwr.app import Message, RecordDict
from flwr.common.constant import SUPERLINK_NODE_ID, ErrorCode
from flwr.serverapp import Grid


class PollingGrid(Grid):
    """``grid`` with :meth:`send_and_receive` polling every ``poll_interval`` seconds."""

    def __init__(self, grid: Grid, poll_interval: float = 0.1, in_flight: int = 0):
        self.inner = grid
        self.poll_interval = float(poll_interval)
        self.in_flight = int(in_flight)  # 0: push every message at once
        self.sent: dict[str, Message] = {}  # message id -> the message pushed

    def set_run(self, run) -> None:
        self.inner.set_run(run)

    @property
    def run(self):
        return self.inner.run

    def create_message(self, content: RecordDict, message_type: str, dst_node_id: int, group_id: str,
                       ttl: float | None = None) -> Message:
        return self.inner.create_message(content, message_type, dst_node_id, group_id, ttl)

    def get_node_ids(self) -> Iterable[int]:
        return self.inner.get_node_ids()

    def get_nodes(self):
        return self.inner.get_nodes()

    def push_messages(self, messages: Iterable[Message]) -> Iterable[str]:
        messages = list(messages)
        ids = list(self.inner.push_messages(messages))  # in the order given (None: not pushed)
        self.sent.update((message_id, msg) for message_id, msg in zip(ids, messages) if message_id is not None)
        return ids

    def pull_messages(self, message_ids: Iterable[str]) -> Iterable[Message]:
        return self.inner.pull_messages(message_ids)

    def send_and_receive(self, messages: Iterable[Message], *, timeout: float | None = None) -> Iterable[Message]:
        """Push ``messages`` (at most ``in_flight`` unanswered at a time); return the replies received
        before ``timeout`` s (None: all). A message never pushed by the deadline gets no reply."""
        waiting = list(messages)
        window = self.in_flight if self.in_flight > 0 else max(1, len(waiting))
        pending: set[str] = set()
        deadline = None if timeout is None else time.monotonic() + timeout
        replies: list[Message] = []
        while waiting or pending:
            if waiting and len(pending) < window:
                batch, waiting = waiting[: window - len(pending)], waiting[window - len(pending):]
                pending.update(self.push_messages(batch))
            got = list(self.pull_messages(pending))
            replies.extend(got)
            pending.difference_update(m.metadata.reply_to_message_id for m in got)
            if (not pending and not waiting) or (deadline is not None and time.monotonic() >= deadline):
                break
            if got and waiting:
                continue  # room in the window: push the next at once
            time.sleep(self.poll_interval if deadline is None else max(0.0, min(self.poll_interval, deadline - time.monotonic())))
        return replies


def replying_node(grid: Grid, reply: Message) -> int:
    """The node ``reply`` answers for: its sender, or for the SuperLink's ``Node Unavailable`` in the
    node's place, the node the message went to (known to a :class:`PollingGrid`; other grids: the sender)."""
    sender = reply.metadata.src_node_id
    if (sender == SUPERLINK_NODE_ID and isinstance(grid, PollingGrid) and reply.has_error()
            and reply.error.code == ErrorCode.NODE_UNAVAILABLE):
        sent = grid.sent.get(reply.metadata.reply_to_message_id)
        return sender if sent is None else sent.metadata.dst_node_id
    return sender
