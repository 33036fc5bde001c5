"""Algorithm 1 in one process: S rounds of broadcast → the strategy's vehicle update → its aggregation.

Each round the strategy configures the round (``configure``: instructions sent with θ̂), the
plain vehicle clients update together (``strategy.update``: for FedAvg their local steps, one
batched computation, :func:`federated.federation.client.fit_many`), any other client is called
alone (``client.fit``: a stand-in for a remote vehicle), and the strategy aggregates the accepted
replies. What the strategy keeps on the vehicles between rounds (``states``) lives here, in memory.

Fault rules (the same as the Flower runner's):
- a vehicle whose ``fit`` raises (an error, or :class:`DroppedOut`), returns nothing, or
  takes longer than ``round_timeout`` seconds is *missing* this round; an in-process call
  cannot be preempted, so a late reply is discarded when it arrives, as a server drops a
  reply after its deadline (a vehicle fitted in a batch takes its share of the batch's time);
- a reply that fails :func:`federated.federation.strategy.check_reply` (NaN/inf, wrong names or
  shapes, outside the model's plausible box) is *rejected*;
- the round aggregates the replies it got if there are at least ``strategy.min_replies``,
  else :class:`FederationError` names the round and every missing/rejected vehicle;
- who was missing or rejected, and why, is logged (logger ``federated.federation.inprocess``) and kept
  in the round history.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from sim.base.progress import progress_bar
from federated.federation.client import Reply, VehicleClient
from federated.federation.strategy import FederationError, Strategy

log = logging.getLogger("federated.federation.inprocess")


class DroppedOut(Exception):
    """Raised by a vehicle that leaves a round (lost link, switched off)."""


@dataclass
class RoundRecord:
    """What happened in one round; ``global_loss`` = Σ α_v L_v(θ̂ at round start)."""

    round: int
    global_loss: float
    replied: list[str]
    missing: dict[str, str] = field(default_factory=dict)
    rejected: dict[str, str] = field(default_factory=dict)
    details: dict = field(default_factory=dict)  # the strategy's own record of the round (IFCA: each vehicle's cluster)

    def to_dict(self) -> dict:
        out = {
            "round": self.round,
            "global_loss": self.global_loss,
            "replied": list(self.replied),
            "missing": dict(self.missing),
            "rejected": dict(self.rejected),
        }
        if self.details:
            out["details"] = dict(self.details)
        return out


@dataclass
class FederationResult:
    """θ̂ after the last round, the round records, and what the strategy left on each vehicle (``states``)."""

    params: dict[str, np.ndarray]
    history: list[RoundRecord]
    states: dict[str, dict] = field(default_factory=dict)


def _update(strategy: Strategy, clients: Sequence, global_params, round_index: int, instructions, states: dict):
    """``strategy.update`` of plain clients; an exception of the whole call is every client's outcome."""
    try:
        results, new_states = strategy.update(clients, {k: v.copy() for k, v in global_params.items()}, round_index,
                                              instructions, states)
    except Exception as exc:  # a failing vehicle must not stop the federation
        return [exc] * len(clients)
    states.update(new_states)
    return results


def collect_replies(
    clients: Sequence, global_params: dict[str, np.ndarray], round_index: int, round_timeout: float | None,
    batched: bool = True, strategy: Strategy | None = None, instructions=None, states: dict | None = None,
) -> tuple[list[Reply], dict[str, str]]:
    """Ask every client for a reply; returns the replies (in client order) and {vehicle: why missing}.

    The clients that are plain :class:`VehicleClient` s reply through ``strategy.update`` (default
    FedAvg's local steps) with ``instructions`` and their ``states`` (updated in place); with
    ``batched`` together (one batched computation, each vehicle's outcome its own), their time the
    batch's shared equally, each vehicle's part of the work; without, one at a time. Any other
    client (a subclass, a stand-in for a remote vehicle) is called alone, ``client.fit(θ̂, round)``.
    """
    if strategy is None:
        from federated.federation.strategies.fedavg import FedAvg

        strategy = FedAvg(global_params, {k: (-np.inf, np.inf) for k in global_params})
    instructions = {} if instructions is None else instructions
    states = {} if states is None else states
    outcomes: dict[int, tuple[Reply | Exception | None, float]] = {}
    plain = [i for i, c in enumerate(clients) if type(c) is VehicleClient]
    for group in ([plain] if batched and plain else [[i] for i in plain]):
        start = time.perf_counter()
        results = _update(strategy, [clients[i] for i in group], global_params, round_index, instructions, states)
        share = (time.perf_counter() - start) / len(group)
        outcomes.update({i: (result, share) for i, result in zip(group, results)})
    for i, client in enumerate(clients):
        if i in outcomes:
            continue
        start = time.perf_counter()
        try:
            result = client.fit({k: v.copy() for k, v in global_params.items()}, round_index)
        except Exception as exc:  # a failing vehicle must not stop the federation
            result = exc
        outcomes[i] = (result, time.perf_counter() - start)
    replies: list[Reply] = []
    missing: dict[str, str] = {}
    for i, client in enumerate(clients):
        name = client.vehicle
        reply, elapsed = outcomes[i]
        if isinstance(reply, DroppedOut):
            missing[name] = f"dropped out ({reply})" if str(reply) else "dropped out"
        elif isinstance(reply, Exception):
            missing[name] = f"error: {type(reply).__name__}: {reply}"
        elif reply is None:
            missing[name] = "no reply"
        elif round_timeout is not None and elapsed > round_timeout:
            missing[name] = f"timed out ({elapsed:.2f} s > {round_timeout:g} s)"
        else:
            replies.append(reply)
    return replies, missing


def run_round(
    clients: Sequence, global_params: dict[str, np.ndarray], strategy: Strategy, round_index: int,
    round_timeout: float | None = None, batched: bool = True, states: dict | None = None,
) -> tuple[dict[str, np.ndarray], RoundRecord]:
    """One round of Algorithm 1 with the fault rules; returns θ̂ and the round record
    (``batched``, ``states``: see :func:`collect_replies`)."""
    instructions = strategy.configure(round_index, global_params)
    replies, missing = collect_replies(clients, global_params, round_index, round_timeout, batched, strategy,
                                       instructions, states)
    accepted: list[Reply] = []
    rejected: dict[str, str] = {}
    for reply in replies:
        reason = strategy.check(reply)
        if reason is None:
            accepted.append(reply)
        else:
            rejected[reply.vehicle] = reason
    for name, why in missing.items():
        log.warning("round %d: vehicle %s missing: %s", round_index, name, why)
    for name, why in rejected.items():
        log.warning("round %d: reply of vehicle %s rejected: %s", round_index, name, why)
    if len(accepted) < strategy.min_replies:
        problems = "; ".join([f"{n} missing ({w})" for n, w in missing.items()] + [f"{n} rejected ({w})" for n, w in rejected.items()])
        raise FederationError(
            f"round {round_index}: {len(accepted)} valid replies of {len(clients)} vehicles, "
            f"fewer than min_replies = {strategy.min_replies}: {problems or 'no vehicles'}"
        )
    new_params = strategy.aggregate(accepted, start=global_params, round_index=round_index)
    record = RoundRecord(
        round=round_index,
        global_loss=strategy.global_loss(accepted),
        replied=[r.vehicle for r in accepted],
        missing=missing,
        rejected=rejected,
        details=strategy.details(accepted, round_index),
    )
    return new_params, record


def run_inprocess(
    clients: Sequence,
    initial_params: dict[str, np.ndarray],
    strategy: Strategy,
    rounds: int,
    round_timeout: float | None = None,
    progress: bool = True,
    desc: str = "federation",
    on_round: Callable[[int, dict[str, np.ndarray]], None] | None = None,
    batched: bool = True,
) -> FederationResult:
    """Algorithm 1: ``rounds`` rounds; returns θ̂_S and the per-round history.

    ``on_round(round, params)`` (optional) sees θ̂ after every round (equivalence tests).
    ``batched`` (default): the plain vehicle clients of a round fit as one computation
    (:func:`collect_replies`); off, every client's ``fit`` is called alone.
    """
    params = {k: np.array(v, dtype=np.float64) for k, v in initial_params.items()}
    history: list[RoundRecord] = []
    states: dict[str, dict] = {}
    bar = progress_bar(range(rounds), desc=desc, disable=not progress, leave=False)
    for r in bar:
        params, record = run_round(clients, params, strategy, r, round_timeout, batched, states)
        history.append(record)
        bar.set_postfix(loss=f"{record.global_loss:.4f}", replies=len(record.replied))
        if on_round is not None:
            on_round(r, {k: v.copy() for k, v in params.items()})
    return FederationResult(params=params, history=history, states=states)
