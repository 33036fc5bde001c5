"""Ditto (Li et al. 2021): a personal model on each vehicle, pulled toward the global one, trained beside it.

Every round vehicle v runs FedAvg's U local steps from θ_t (its reply; the server averages as
FedAvg) and, beside them, U steps of its personal model v_v on

    h_v(v) = L_v(v) + (λ/2)·‖v − θ_t‖²₂

from its v_v of the last round it took part in (θ_t the first time), kept in its client state
(:mod:`~federated.federation.strategies.personal`). ``lam`` λ ≥ 0 (a method's option): λ = 0 is
the vehicle's own model trained on from θ̂ each round, a large λ the global one. Both parts are
the family's fleet-batched training (the personal part its anchored call, as FedProx's). The
method's models are the personal v_v (the ``personal`` personalization).
"""
from __future__ import annotations

from dataclasses import dataclass

from federated.federation.client import fit_many
from federated.federation.strategies.domain import number
from federated.federation.strategies.fedavg import FedAvg
from federated.federation.strategies.personal import personal_steps, state_params


@dataclass(frozen=True)
class DittoOptions:
    """``lam``: λ ≥ 0, the personal model's pull toward θ̂ (loss per squared parameter unit)."""

    lam: float | str = 0.1

    def __post_init__(self):
        number("lam", self.lam, 0.0, folds=True)


class Ditto(FedAvg):
    """FedAvg's global rounds and a personal model per vehicle (see the module docstring)."""

    name = "ditto"
    grid = {"lam": (0.01, 0.1, 1.0)}
    Options = DittoOptions

    def configure(self, round_index, params) -> dict:
        return {"lam": float(self.options.lam)}

    def update(self, clients, params, round_index, instructions, states):
        replies = fit_many(clients, params, round_index)
        starts = [state_params(states.get(c.vehicle), params) or params for c in clients]
        steps = clients[0].settings.local_steps if clients else 0
        personal = personal_steps(clients, starts, [params] * len(clients), 0.5 * float(instructions["lam"]), steps,
                                  round_index, "personal")
        outcomes, new_states = [], dict(states)
        for client, reply, own in zip(clients, replies, personal):
            if isinstance(own, Exception) and not isinstance(reply, Exception):
                reply = own  # the vehicle's round failed in its personal part
            if not isinstance(own, Exception):
                new_states[client.vehicle] = own
            outcomes.append(reply)
        return outcomes, new_states
