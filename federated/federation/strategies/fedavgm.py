"""FedAvgM (Hsu et al. 2019): FedAvg with server momentum.

With Δ_t = Σ_v α_v θ_v − θ_t (:mod:`~federated.federation.strategies.server_step`):

    m_t = β·m_{t−1} + Δ_t,   θ_{t+1} = θ_t + η·m_t,   m_{−1} = 0

``momentum`` β ∈ [0, 1), ``server_lr`` η > 0 (method options); η = 1, β = 0 is FedAvg.
"""
from __future__ import annotations

from dataclasses import dataclass

from federated.federation.strategies.domain import number
from federated.federation.strategies.server_step import ServerStep


@dataclass(frozen=True)
class FedAvgMOptions:
    """``server_lr``: η > 0; ``momentum``: β ∈ [0, 1)."""

    server_lr: float = 1.0
    momentum: float | str = 0.5

    def __post_init__(self):
        number("server_lr", self.server_lr, 0.0, above=True)
        number("momentum", self.momentum, 0.0, 1.0, below=True, folds=True)


class FedAvgM(ServerStep):
    """Server momentum over FedAvg's pseudo-gradient (see the module docstring)."""

    name = "fedavgm"
    grid = {"momentum": (0.0, 0.5, 0.9)}
    Options = FedAvgMOptions

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.velocity = None  # m_{t−1}

    def step(self, params, delta):
        beta, lr = float(self.options.momentum), float(self.options.server_lr)
        previous = self.velocity or {k: 0.0 * v for k, v in delta.items()}
        self.velocity = {k: beta * previous[k] + delta[k] for k in delta}
        return {k: params[k] + lr * self.velocity[k] for k in delta}
