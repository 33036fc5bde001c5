"""FedYogi (Reddi et al. 2021, Algorithm 2): FedAdam with Yogi's additive second moment.

As :mod:`~federated.federation.strategies.fedadam` but, elementwise,

    v_t = v_{t−1} − (1 − β₂)·Δ_t²·sign(v_{t−1} − Δ_t²)

so v grows or shrinks by at most (1 − β₂)·Δ² a round (Zaheer et al. 2018): a large Δ cannot
make the effective step collapse at once. Same options as FedAdam.
"""
from __future__ import annotations

import numpy as np

from federated.federation.strategies.fedadam import FedAdam


class FedYogi(FedAdam):
    """FedAdam with Yogi's second moment (see the module docstring)."""

    name = "fedyogi"

    def second_moment(self, previous, delta):
        squared = delta ** 2
        return previous - (1.0 - float(self.options.beta2)) * squared * np.sign(previous - squared)
