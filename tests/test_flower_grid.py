"""PollingGrid's window: at most ``in_flight`` messages pushed and unanswered, every reply returned.

The inner grid here is a stand-in for the one Flower hands a ServerApp (a real one needs a
running SuperLink; the Flower runs of tests/test_flower_runs.py go through PollingGrid with
real processes). It answers each pushed message after ``delay`` pulls and records how many
were outstanding, so the window's bound is observed, not assumed.
"""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from federated.federation.flower.grid import PollingGrid


class CountingGrid:
    """Answers message k after ``delay`` pulls; ``peak`` = most messages pushed and unanswered at once."""

    def __init__(self, delay: int = 2, silent: frozenset = frozenset()):
        self.delay, self.silent = delay, silent
        self.outstanding: dict[str, int] = {}
        self.peak = 0
        self.pushes: list[int] = []

    def push_messages(self, messages):
        ids = [f"m{m}" for m in messages]
        self.pushes.append(len(ids))
        self.outstanding.update({i: 0 for i in ids})
        self.peak = max(self.peak, len(self.outstanding))
        return ids

    def pull_messages(self, ids):
        out = []
        for i in list(ids):
            if i in self.outstanding and i not in self.silent:
                self.outstanding[i] += 1
                if self.outstanding[i] >= self.delay:
                    del self.outstanding[i]
                    out.append(SimpleNamespace(metadata=SimpleNamespace(reply_to_message_id=i)))
        return out


@pytest.mark.parametrize("in_flight, peak", [(0, 50), (8, 8), (1, 1)])
def test_the_window_bounds_outstanding_messages_and_every_reply_comes_back(in_flight, peak):
    inner = CountingGrid()
    grid = PollingGrid(inner, poll_interval=0.0, in_flight=in_flight)
    replies = grid.send_and_receive(range(50), timeout=None)
    assert sorted(r.metadata.reply_to_message_id for r in replies) == sorted(f"m{k}" for k in range(50))
    assert inner.peak == peak
    assert sum(inner.pushes) == 50 and not inner.outstanding


def test_a_silent_node_ends_at_the_deadline_and_messages_never_pushed_get_no_reply():
    inner = CountingGrid(delay=1, silent=frozenset({"m0"}))
    grid = PollingGrid(inner, poll_interval=0.01, in_flight=1)
    replies = grid.send_and_receive(range(3), timeout=0.2)
    assert replies == []  # m0 holds the only slot until the deadline: m1, m2 are never pushed
    assert inner.pushes == [1]
