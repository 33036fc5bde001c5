"""APFL (Deng et al. 2020): each vehicle's model is a learned mix of a personal model and the global one.

Every round vehicle v runs FedAvg's U local steps from θ_t (its reply; the server averages as
FedAvg) and, beside them, U steps of its personal GP v_v on its own loss, from its v_v of the
last round (θ_t the first time); then one gradient step on its mixing weight

    α_v ← clip(α_v − η_α·∂/∂α ½·mean_i (t_i − α·μ_p(z_i) − (1 − α)·μ_g(z_i))², 0, 1)

with μ_p, μ_g the personal and global (θ_t) GPs' predictive means at held-out points of its
own training data (its fixed evenly spaced subset of ≤ 2·``eval_cap`` points: the even ones
condition, the odd ones are predicted). v_v and α_v are its client state; the method's model is
the mix of the two predictives (:class:`~federated.model.kinds.gp_mixture.GPMixture`, the
``mix`` personalization). The paper mixes parameters and trains v on the mixed model's loss; a
GP's predictive is not linear in its hyperparameters, so here the predictive means mix and v
trains on its own loss (the family's fleet-batched steps). ``alpha``: α's start in [0, 1];
``alpha_lr`` η_α ≥ 0 (0: α fixed).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from federated.federation.client import fit_many
from federated.federation.strategies.domain import number
from federated.federation.strategies.fedavg import FedAvg
from federated.federation.strategies.personal import personal_steps, started, state_params
from federated.federation.strategy import check_reply
from federated.model.families.gp import GPFamily
from federated.model.gp.gaussian_process import conditioning_indices
from federated.model.kinds.gp_mixture import ALPHA, mixture_bounds, mixture_record

PHASE = "personal"


@dataclass(frozen=True)
class APFLOptions:
    """``alpha``: α's start in [0, 1] (the personal model's weight); ``alpha_lr``: η_α ≥ 0."""

    alpha: float | str = 0.5
    alpha_lr: float = 1.0

    def __post_init__(self):
        number("alpha", self.alpha, 0.0, 1.0, folds=True)
        number("alpha_lr", self.alpha_lr, 0.0)


def gp_problem(cls, family) -> str | None:
    if not isinstance(family, GPFamily):
        return (f"{cls.name} mixes two GP predictive means, and family {family.name!r} is not a GP")
    return None


def held_out_means(client, personal, global_) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(μ_p, μ_g, t) at the held-out half of the vehicle's evaluation subset (records ``personal``, ``global_``)."""
    sub = conditioning_indices(client.num_examples, 2 * client.settings.eval_cap)
    fit, held = sub[0::2], sub[1::2]
    if len(held) == 0:
        held = fit
    means = []
    for model in started([client, client], [personal, global_]):
        model.condition(client.z[fit], client.t[fit])
        means.append(model.predict_standardized(client.z[held]))
    return means[0], means[1], client.t[held]


def alpha_step(alpha: float, mu_p: np.ndarray, mu_g: np.ndarray, t: np.ndarray, lr: float) -> float:
    """One projected gradient step of ½·mean (t − α μ_p − (1 − α) μ_g)² in α."""
    mix = alpha * mu_p + (1.0 - alpha) * mu_g
    grad = float(np.mean((mix - t) * (mu_p - mu_g)))
    return float(np.clip(alpha - lr * grad, 0.0, 1.0))


class APFL(FedAvg):
    """FedAvg's global rounds, a personal model and a mixing weight per vehicle (see the module docstring)."""

    name = "apfl"
    grid = {"alpha": (0.25, 0.5, 0.75)}
    Options = APFLOptions

    @classmethod
    def problem(cls, family, setup, options):
        return gp_problem(cls, family)

    def configure(self, round_index, params) -> dict:
        return {"alpha": float(self.options.alpha), "alpha_lr": float(self.options.alpha_lr)}

    def check(self, reply):
        """A round's reply is the global record; a personalized one (from a node, after the rounds) the mixture's."""
        if ALPHA in reply.params:
            return check_reply(reply, mixture_record(self.template, self.template, 0.5), mixture_bounds(self.bounds))
        return super().check(reply)

    def update(self, clients, params, round_index, instructions, states):
        replies = fit_many(clients, params, round_index)
        starts = [state_params(states.get(c.vehicle), params) or params for c in clients]
        steps = clients[0].settings.local_steps if clients else 0
        personal = personal_steps(clients, starts, [params] * len(clients), 0.0, steps, round_index, PHASE)
        outcomes, new_states = [], dict(states)
        for client, reply, own in zip(clients, replies, personal):
            if isinstance(own, Exception) or isinstance(reply, Exception):
                outcomes.append(own if isinstance(own, Exception) and not isinstance(reply, Exception) else reply)
                continue
            state = states.get(client.vehicle) or {}
            alpha = float(np.asarray(state[ALPHA]).reshape(-1)[0]) if ALPHA in state else float(instructions["alpha"])
            try:
                alpha = alpha_step(alpha, *held_out_means(client, own, params), float(instructions["alpha_lr"]))
            except Exception as exc:  # noqa: BLE001 (the vehicle's own failure)
                outcomes.append(exc)
                continue
            new_states[client.vehicle] = {**own, ALPHA: np.array([alpha])}
            outcomes.append(reply)
        return outcomes, new_states
