"""A server optimiser over FedAvg's pseudo-gradient (Reddi et al. 2021, "Adaptive Federated Optimization"):
the base of FedAvgM, FedAdam and FedYogi.

Each round the vehicles run FedAvg's U local steps from θ_t; the server forms

    Δ_t = Σ_v α_v θ_v − θ_t        (α_v = N_v / Σ N, FedAvg's mean minus the round's start)

and takes one step of its own optimiser along Δ_t (its state — momentum, second moments — kept
in the strategy between rounds, on the coordinator in-process and in the ServerApp on Flower),
then projects θ_{t+1} onto the shared record's plausible box (:meth:`Strategy.check`'s bounds).
A step of 1·Δ_t is FedAvg.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence

import numpy as np

from federated.federation.client import Reply
from federated.federation.strategies.domain import private_problem
from federated.federation.strategies.fedavg import FedAvg
from federated.federation.strategy import weighted_mean


class ServerStep(FedAvg, ABC):
    """FedAvg's vehicles, a server optimiser's step (subclasses write :meth:`step`)."""

    @classmethod
    def problem(cls, family, setup, options):
        return private_problem(cls, setup)

    @abstractmethod
    def step(self, params: dict[str, np.ndarray], delta: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """θ_{t+1} from θ_t and Δ_t (before the projection); updates the optimiser's state."""

    def aggregate(self, replies: Sequence[Reply], start: Mapping[str, np.ndarray] | None = None,
                  round_index: int = 0) -> dict[str, np.ndarray]:
        mean = super().aggregate(replies, start, round_index)
        if start is None:
            raise ValueError(f"{self.name} needs the round's start θ_t (start=)")
        theta = {k: np.asarray(start[k], dtype=np.float64) for k in mean}
        moved = self.step(theta, {k: mean[k] - theta[k] for k in mean})
        return {k: np.clip(v, *self.bounds[k]) if k in self.bounds else v for k, v in moved.items()}
