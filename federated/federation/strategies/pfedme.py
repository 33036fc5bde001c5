"""pFedMe (Dinh et al. 2020): personal models by Moreau envelopes; the global one moves toward them.

Vehicle v, in round t, from w = θ_t: R outer steps, each

    θ̃ ≈ argmin_θ L_v(θ) + (λ/2)·‖θ − w‖²₂     (K inner steps of the family's training, from the last θ̃)
    w ← w − η·λ·(w − θ̃)                        (η: the vehicles' learning rate, ``[federated] lr``)

with R = max(1, ⌊U / K⌋), so the vehicle spends about FedAvg's U steps (U = ``local_steps``);
it replies w, keeps θ̃ in its client state (its personal model, the ``personal``
personalization), and the server mixes

    θ_{t+1} = (1 − β)·θ_t + β·Σ_v α_v w_v       (α_v = N_v / Σ N).

``lam`` λ ≥ 0, ``inner_steps`` K ≥ 1, ``beta`` β ∈ (0, 1] (method options); w and θ̃ stay in the
family's training box. The inner steps draw fresh minibatches (the paper reuses one per outer
step): they are the family's fleet-batched anchored call, as Ditto's and FedProx's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from federated.federation.client import Reply
from federated.federation.strategies.domain import integer, number, private_problem
from federated.federation.strategies.fedavg import FedAvg
from federated.federation.strategies.personal import each_or_alone, personal_steps, started


@dataclass(frozen=True)
class PFedMeOptions:
    """``lam`` λ ≥ 0 (the envelope's pull), ``inner_steps`` K ≥ 1, ``beta`` β ∈ (0, 1] (the server's mixing)."""

    lam: float | str = 1.0
    inner_steps: int = 5
    beta: float = 1.0

    def __post_init__(self):
        number("lam", self.lam, 0.0, folds=True)
        integer("inner_steps", self.inner_steps, 1)
        number("beta", self.beta, 0.0, 1.0, above=True)


class PFedMe(FedAvg):
    """pFedMe's vehicles and server (see the module docstring)."""

    name = "pfedme"
    grid = {"lam": (1.0, 5.0, 15.0)}
    Options = PFedMeOptions

    @classmethod
    def problem(cls, family, setup, options):
        return private_problem(cls, setup)

    def configure(self, round_index, params) -> dict:
        return {"lam": float(self.options.lam), "inner_steps": int(self.options.inner_steps)}

    def update(self, clients, params, round_index, instructions, states):
        if not clients:
            return [], states
        lam, inner = float(instructions["lam"]), int(instructions["inner_steps"])
        settings = clients[0].settings
        outer = max(1, settings.local_steps // inner)
        at_global = each_or_alone(clients, lambda group: group[0].family.losses(
            started(group, [params] * len(group)), [c.z for c in group], [c.t for c in group],
            group[0].settings.eval_cap, [c.vehicle for c in group]))
        w = [dict(params) for _ in clients]
        personal: list = [dict(params) for _ in clients]
        failed: dict[int, Exception] = {i: x for i, x in enumerate(at_global) if isinstance(x, Exception)}
        for r in range(outer):
            live = [i for i in range(len(clients)) if i not in failed]
            done = personal_steps([clients[i] for i in live], [personal[i] for i in live], [w[i] for i in live],
                                  0.5 * lam, inner, round_index, f"pfedme{r}")
            for i, theta in zip(live, done):
                if isinstance(theta, Exception):
                    failed[i] = theta
                    continue
                personal[i] = theta
                rate = settings.sgd.lr * lam
                box = clients[i].model.train_box()
                w[i] = {k: np.clip(w[i][k] - rate * (w[i][k] - theta[k]), *box.get(k, (-np.inf, np.inf)))
                        for k in w[i]}
        outcomes, new_states = [], dict(states)
        for i, client in enumerate(clients):
            if i in failed:
                outcomes.append(failed[i])
                continue
            new_states[client.vehicle] = personal[i]
            outcomes.append(Reply(vehicle=client.vehicle, params={k: np.array(v, dtype=np.float64) for k, v in w[i].items()},
                                  num_examples=client.num_examples, metrics={"loss_at_global": float(at_global[i])}))
        return outcomes, new_states

    def aggregate(self, replies, start=None, round_index=0):
        mean = super().aggregate(replies, start, round_index)
        beta = float(self.options.beta)
        if start is None or beta == 1.0:
            return mean
        return {k: (1.0 - beta) * np.asarray(start[k], dtype=np.float64) + beta * mean[k] for k in mean}
