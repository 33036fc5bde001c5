"""FedAdam (Reddi et al. 2021, Algorithm 2): an Adam step of the server along FedAvg's pseudo-gradient.

With Δ_t = Σ_v α_v θ_v − θ_t (:mod:`~federated.federation.strategies.server_step`), elementwise:

    m_t = β₁·m_{t−1} + (1 − β₁)·Δ_t
    v_t = β₂·v_{t−1} + (1 − β₂)·Δ_t²
    θ_{t+1} = θ_t + η·m_t / (√v_t + τ),    m_{−1} = 0, v_{−1} = τ²

(no bias correction, as the paper's algorithm). ``server_lr`` η > 0, ``beta1`` β₁ ∈ [0, 1),
``beta2`` β₂ ∈ [0, 1), ``tau`` τ > 0 (the adaptivity floor, parameter units).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from federated.federation.strategies.domain import number
from federated.federation.strategies.server_step import ServerStep


@dataclass(frozen=True)
class FedAdamOptions:
    """``server_lr`` η > 0, ``beta1`` β₁ and ``beta2`` β₂ in [0, 1), ``tau`` τ > 0."""

    server_lr: float | str = 0.1
    beta1: float = 0.9
    beta2: float = 0.99
    tau: float = 1e-3

    def __post_init__(self):
        number("server_lr", self.server_lr, 0.0, above=True, folds=True)
        number("beta1", self.beta1, 0.0, 1.0, below=True)
        number("beta2", self.beta2, 0.0, 1.0, below=True)
        number("tau", self.tau, 0.0, above=True)


class FedAdam(ServerStep):
    """The server's Adam step (see the module docstring); FedYogi changes :meth:`second_moment` only."""

    name = "fedadam"
    grid = {"server_lr": (0.01, 0.03, 0.1)}
    Options = FedAdamOptions

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.first = None  # m_{t−1}
        self.second = None  # v_{t−1}

    def second_moment(self, previous: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """v_t from v_{t−1} and Δ_t: Adam's exponential average of Δ²."""
        beta2 = float(self.options.beta2)
        return beta2 * previous + (1.0 - beta2) * delta ** 2

    def step(self, params, delta):
        o = self.options
        tau = float(o.tau)
        first = self.first or {k: np.zeros_like(v) for k, v in delta.items()}
        second = self.second or {k: np.full_like(v, tau ** 2) for k, v in delta.items()}
        self.first = {k: float(o.beta1) * first[k] + (1.0 - float(o.beta1)) * delta[k] for k in delta}
        self.second = {k: self.second_moment(second[k], delta[k]) for k in delta}
        return {k: params[k] + float(o.server_lr) * self.first[k] / (np.sqrt(self.second[k]) + tau) for k in delta}
