"""The ServerApp's Flower ``Strategy``: our FedAvg and our fault rules, on Flower messages.

:class:`FleetFedAvg` implements Flower's message-based ``Strategy`` interface, so
``Strategy.start`` (Flower's round loop) drives it, but its aggregation is ours:

- ``configure_train`` addresses one ``train`` message to every vehicle's node (the fleet
  found by the identify step), never a random sample: Flower's sampling waits for
  ``min_available_nodes`` and can otherwise select fewer nodes than the fleet;
- ``aggregate_train`` decodes every reply (:func:`reply_from_content`) and hands the
  round to :func:`federated.federation.inprocess.run_round` through stand-ins for the vehicles, so
  the in-process rules apply unchanged: a vehicle whose node returned an error, or no
  reply before the round deadline, is *missing*; a reply failing
  :func:`federated.federation.strategy.check_reply` (NaN/inf, out of range, wrong shapes) is
  *rejected*; both are logged; fewer than ``min_replies`` accepted replies raise
  :class:`FederationError`; θ̂ = Σ α_v θ_v with α_v = N_v/ΣN (Flower's ``num-examples``)
  over the accepted replies in fleet order, exactly as in-process.

There is no federated evaluation step (``configure_evaluate`` sends nothing): scoring
happens after personalization, as in the pipeline.
"""
from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterable, Mapping

import numpy as np
from flwr.app import ArrayRecord, ConfigRecord, Message, MessageType, MetricRecord, RecordDict
from flwr.serverapp import Grid
from flwr.serverapp.strategy import Strategy as FlowerStrategy

from federated.federation.client import Reply
from federated.federation.flower.grid import replying_node
from federated.federation.flower.records import INFO, PARAMS, ROUND, MalformedReply, content_summary, params_from_record, params_record, reply_from_content
from federated.federation.inprocess import DroppedOut, RoundRecord, run_round
from federated.federation.strategy import Strategy

log = logging.getLogger("federated.federation.flower")


class RemoteError(RuntimeError):
    """The vehicle's node answered with an error (its ClientApp raised)."""


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_FLOWER_MESSAGE = re.compile(r"Message: (.*?)(?:'>)?\s*$", re.S)


def short_reason(reason: str | None, limit: int = 300) -> str:
    """An error reply's reason without Flower's/Ray's wrapping (tracebacks, colour codes)."""
    text = _ANSI.sub("", reason or "no reason given").strip()
    found = _FLOWER_MESSAGE.findall(text)
    if found:
        text = found[-1].strip()
    elif "\n" in text:
        text = [line for line in text.splitlines() if line.strip()][-1].strip()
    return text if len(text) <= limit else text[: limit - 3] + "..."


class _Received:
    """A vehicle as :func:`run_round` sees it: ``fit`` gives what its node sent this round."""

    def __init__(self, vehicle: str, reply: Reply | None, problem: Exception | None):
        self.vehicle = vehicle
        self._reply = reply
        self._problem = problem

    def fit(self, global_params, round_index) -> Reply:
        if self._problem is not None:
            raise self._problem
        return self._reply


def decode_replies(
    fleet: Mapping[str, int], replies: Iterable[Message], deadline: float | None,
    node_of: Callable[[Message], int] = lambda msg: msg.metadata.src_node_id,
) -> list[_Received]:
    """One stand-in per fleet vehicle (fleet order) from the round's reply messages, each the reply
    of the node ``node_of`` names (:func:`federated.federation.flower.grid.replying_node`)."""
    by_node = {node_of(msg): msg for msg in replies}
    received = []
    for vehicle, node_id in fleet.items():
        msg = by_node.get(node_id)
        if msg is None:
            why = "no reply before the round deadline" + (f" ({deadline:g} s)" if deadline else "")
            received.append(_Received(vehicle, None, DroppedOut(why)))
        elif msg.has_error():
            received.append(_Received(vehicle, None, RemoteError(short_reason(msg.error.reason))))
        else:
            try:
                received.append(_Received(vehicle, reply_from_content(msg.content, vehicle), None))
            except MalformedReply as exc:
                received.append(_Received(vehicle, None, exc))
    return received


class FleetFedAvg(FlowerStrategy):
    """Flower strategy running our strategy (``fedavg``: any :class:`~federated.federation.strategy.Strategy`, the
    method's) over a known fleet ``{vehicle: node_id}``; each round's ``configure`` instructions travel in
    the train messages' info record beside the round index.

    ``round_timeout`` (s) is the deadline for a round's replies and the messages' TTL;
    ``on_round(record, params)`` sees every round's record and θ̂; ``audit`` (a list,
    appended to) collects :func:`content_summary` of every message sent and received.
    """

    def __init__(
        self,
        fedavg: Strategy,
        fleet: Mapping[str, int],
        round_timeout: float,
        on_round: Callable[[RoundRecord, dict[str, np.ndarray]], None] | None = None,
        audit: list[dict] | None = None,
    ):
        self.fedavg = fedavg
        self.fleet = dict(fleet)
        self.round_timeout = float(round_timeout)
        self.on_round = on_round
        self.history: list[RoundRecord] = []
        self.round_params: list[dict[str, np.ndarray]] = []
        self.audit: list[dict] = [] if audit is None else audit
        self._current: dict[str, np.ndarray] | None = None
        self._grid: Grid | None = None

    def summary(self) -> None:
        log.info("FleetFedAvg: %d vehicles, min_replies %d, round deadline %g s",
                 len(self.fleet), self.fedavg.min_replies, self.round_timeout)

    def configure_train(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid) -> Iterable[Message]:
        self._current = params_from_record(arrays)
        instructions = self.fedavg.configure(server_round - 1, self._current)
        self._grid = grid
        messages = []
        for vehicle, node_id in self.fleet.items():
            content = RecordDict({PARAMS: arrays, INFO: ConfigRecord({ROUND: server_round - 1, **instructions})})
            self.audit.append({"phase": "train", "round": server_round - 1, "to": vehicle, **content_summary(content)})
            messages.append(Message(content=content, dst_node_id=node_id, message_type=MessageType.TRAIN,
                                    group_id=str(server_round), ttl=self.round_timeout))
        return messages

    def aggregate_train(self, server_round: int, replies: Iterable[Message]) -> tuple[ArrayRecord | None, MetricRecord | None]:
        replies = list(replies)
        for msg in replies:
            if not msg.has_error():
                sender = next((v for v, n in self.fleet.items() if n == msg.metadata.src_node_id), "?")
                self.audit.append({"phase": "train", "round": server_round - 1, "from": sender, **content_summary(msg.content)})
        received = decode_replies(self.fleet, replies, self.round_timeout, lambda msg: replying_node(self._grid, msg))
        params, record = run_round(received, self._current, self.fedavg, server_round - 1, round_timeout=None)
        self.history.append(record)
        self.round_params.append({k: v.copy() for k, v in params.items()})
        if self.on_round is not None:
            self.on_round(record, params)
        return params_record(params), MetricRecord({"global-loss": record.global_loss, "replies": len(record.replied)})

    def configure_evaluate(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid) -> Iterable[Message]:
        return []

    def aggregate_evaluate(self, server_round: int, replies: Iterable[Message]) -> MetricRecord | None:
        return None
