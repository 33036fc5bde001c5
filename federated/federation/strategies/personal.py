"""Personal models kept on the vehicle between rounds (Ditto, pFedMe): their batched steps and the ``personal``
personalization that reads them.

A strategy that trains a personal model beside the global one keeps it in its client state,
``states[vehicle] = {name: array}`` (the family's shared record): in memory in-process, in the
node's ``context.state`` on Flower. :func:`personal_steps` runs the family's own training of
those models, fleet-batched (the family's ``train`` with per-vehicle starts and anchors: the
penalty ``weight·‖θ − anchor‖²`` is Ditto's and pFedMe's proximal term, the same call FedProx
and Eq. 8 make), each vehicle's failure its own. :class:`Personal` makes each vehicle's model
from its state: the personal parameters conditioned on its own data (a vehicle without state,
one that never replied, takes θ̂).
"""
from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence

import numpy as np

from federated.federation.client import by_settings, train_together
from federated.federation.strategy import Personalization


def each_or_alone(clients: Sequence, work) -> list:
    """``work(group)`` (a list, one result per client of ``group``) over every group of clients with equal family
    and settings, batched; when a batch fails, each of its clients alone, so a failing vehicle's outcome is its own
    exception and the others' results are theirs (but for rounding)."""
    out: list = [None] * len(clients)
    for members in by_settings(clients):
        group = [clients[i] for i in members]
        try:
            results = work(group)
        except Exception:  # noqa: BLE001 (one vehicle's failure: find whose)
            results = []
            for client in group:
                try:
                    results.append(work([client])[0])
                except Exception as exc:  # noqa: BLE001 (that vehicle's outcome)
                    results.append(exc)
        for i, result in zip(members, results):
            out[i] = result
    return out


def started(clients: Sequence, starts: Sequence[Mapping[str, np.ndarray]]) -> list:
    """A fresh copy of every client's template at its own ``starts[i]``."""
    models = [copy.deepcopy(c.model) for c in clients]
    for model, start in zip(models, starts):
        model.set_shared({k: np.asarray(v, dtype=np.float64) for k, v in start.items()})
    return models


def personal_steps(clients: Sequence, starts: Sequence[Mapping[str, np.ndarray]],
                   anchors: Sequence[Mapping[str, np.ndarray]], weight: float, steps: int, round_index: int,
                   phase: str) -> list:
    """Each client's model from ``starts[i]`` after ``steps`` of its family's training on its own data with the
    penalty ``weight·‖θ − anchors[i]‖²`` (minibatch seeds of (vehicle, round, ``phase``)); per client its
    ``get_shared()`` record, or the exception its own training raised."""
    index = {id(c): i for i, c in enumerate(clients)}

    def work(group):
        members = [index[id(c)] for c in group]
        models = started(group, [starts[i] for i in members])
        train_together(group, models, steps, [c._seed(round_index, phase) for c in group],
                       [anchors[i] for i in members], weight)
        return [m.get_shared() for m in models]

    return each_or_alone(clients, work)


def state_params(state: Mapping[str, np.ndarray] | None, names) -> dict[str, np.ndarray] | None:
    """The family's record (the entries of ``names``) out of a vehicle's state, None if it has none."""
    if not state or not all(k in state for k in names):
        return None
    return {k: np.asarray(state[k], dtype=np.float64) for k in names}


class Personal(Personalization):
    """Each vehicle's personal model of its client state (Ditto's v, pFedMe's θ̃), conditioned on its own data;
    θ̂ conditioned for a vehicle without state."""

    name = "personal"
    standalone = True

    def personalize(self, clients, params, instructions, states) -> list:
        out = []
        for client in clients:
            own = state_params(states.get(client.vehicle), params)
            out.append(client.conditioned(own if own is not None else params))
        return out
