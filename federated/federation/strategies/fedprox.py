"""FedProx (Li et al. 2020): FedAvg whose local objective keeps each vehicle near the round's θ̂.

Vehicle v minimises, for its U local steps of round t,

    h_v(θ) = L_v(θ) + (μ/2)·‖θ − θ_t‖²₂

(the squared norm of the paper's Eq. 2; Flower's FedProx docstrings print it unsquared), over
every entry of the shared record in the space it is averaged in; the server averages as FedAvg.
μ ≥ 0 (``mu``, a method's option; μ = 0 is FedAvg) travels with θ̂ as the round's instruction.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from federated.federation.client import fit_many
from federated.federation.strategies.fedavg import FedAvg


@dataclass(frozen=True)
class FedProxOptions:
    """``mu``: the proximal weight μ (≥ 0, units of the loss per squared parameter unit)."""

    mu: float | str = 0.01

    def __post_init__(self):
        if self.mu == "folds":  # chosen on training folds (federated.pipelines.tuning)
            return
        if isinstance(self.mu, bool) or not isinstance(self.mu, (int, float)) or not math.isfinite(self.mu) \
                or self.mu < 0:
            raise ValueError(f"mu: must be a finite number >= 0, got {self.mu!r}")


class FedProx(FedAvg):
    """FedAvg with the proximal local objective (see the module docstring)."""

    name = "fedprox"
    Options = FedProxOptions
    grid = {"mu": (0.001, 0.01, 0.1)}

    def configure(self, round_index, params) -> dict:
        return {"mu": float(self.options.mu)}

    def update(self, clients, params, round_index, instructions, states):
        return fit_many(clients, params, round_index, proximal=0.5 * float(instructions["mu"])), states
