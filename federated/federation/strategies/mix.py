"""APFL's personalization: each vehicle's mix of its personal GP and the global one, with its learned α.

From the vehicle's client state (APFL's v_v and α_v; a vehicle without state: θ̂ for both and
the method's ``alpha``): :class:`~federated.model.kinds.gp_mixture.GPMixture` of v_v and θ̂, each
conditioned on the vehicle's own data.
"""
from __future__ import annotations

import numpy as np

from federated.federation.strategies.apfl import APFLOptions, gp_problem
from federated.federation.strategies.personal import state_params
from federated.federation.strategy import Personalization
from federated.model.kinds.gp_mixture import ALPHA, GPMixture, split_record


class Mix(Personalization):
    """α_v·personal + (1 − α_v)·global (see the module docstring)."""

    name = "mix"
    standalone = True
    Options = APFLOptions

    @classmethod
    def problem(cls, family, setup, options):
        return gp_problem(cls, family)

    def personalize(self, clients, params, instructions, states) -> list:
        out = []
        for client in clients:
            state = states.get(client.vehicle) or {}
            own = state_params(state, params)
            alpha = float(np.asarray(state[ALPHA]).reshape(-1)[0]) if ALPHA in state and own is not None \
                else float(self.options.alpha)
            out.append(GPMixture(client.conditioned(own if own is not None else params), client.conditioned(params),
                                 alpha))
        return out

    def model_from(self, client, params):
        personal, global_, alpha = split_record(params)
        return GPMixture(client.conditioned(personal), client.conditioned(global_), alpha)
