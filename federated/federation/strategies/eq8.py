"""Eq. 8 of the paper (sign corrected): each vehicle's own parameters from the last θ̂.

From θ̂ the vehicle minimises on its own data

    L_v(θ) + ω‖θ − θ̂‖²₂

for ``personalization_steps`` minibatch steps of its family's training (``[federated]``
``personalization_steps``, ``omega``); the paper prints ``− ω‖θ̂ − θ‖²``, which would reward
moving away from θ̂ and is unbounded below. ``omega`` (a method's option) overrides
``[federated] omega``; ``omega = "folds"`` lets the family choose one fleet ω on its vehicles'
training folds (its ``choose_weight``; the calibrated law's), recorded under the family's
``record_key`` in metrics.json.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from federated.federation.client import personalize_many
from federated.federation.strategy import Personalization

FOLDS = "folds"


@dataclass(frozen=True)
class Eq8Options:
    """``omega``: ω ≥ 0, or ``"folds"`` (chosen on training folds by the family); None: ``[federated] omega``."""

    omega: float | str | None = None

    def __post_init__(self):
        w = self.omega
        if w is None or w == FOLDS:
            return
        if isinstance(w, bool) or not isinstance(w, (int, float)) or math.isnan(w) or w < 0:
            raise ValueError(f'omega: must be a number >= 0 or "{FOLDS}", got {w!r}')


class Eq8(Personalization):
    """Eq. 8 from θ̂ on every vehicle (see the module docstring)."""

    name = "eq8"
    Options = Eq8Options

    def configure(self, clients, params):
        w = self.options.omega
        if w == FOLDS:
            weight, record = clients[0].family.choose_weight(clients, params)
            return {"omega": float(weight)}, record
        return {"omega": float(self.fed.omega if w is None else w)}, None

    def personalize(self, clients, params, instructions, states) -> list:
        """Each client's personalized model, conditioned on its own data (its steps batched over the clients)."""
        return personalize_many(clients, params, weight=float(instructions["omega"]))
