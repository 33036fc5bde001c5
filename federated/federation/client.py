"""A vehicle: its own data, local training (Alg. 2), personalization (Eq. 8).

Everything a vehicle sends is a :class:`Reply`: its name, the shared-parameter record
(copies, float64, the names and shapes the model declares), its example count N_v and a
few scalar metrics. No data array ever leaves a vehicle; the data stays in the client.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from federated.model.training import SGDSettings, evaluation_loss, sgd_steps, stream_seed


@dataclass(frozen=True)
class Reply:
    """What one vehicle sends back after a round: parameters and a count, nothing else."""

    vehicle: str
    params: dict[str, np.ndarray]
    num_examples: int
    metrics: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ClientSettings:
    """Per-vehicle training settings: U local steps, optimiser, personalization (ω, steps)."""

    local_steps: int = 25
    sgd: SGDSettings = SGDSettings()
    personalization_steps: int = 100
    omega: float = 1.0
    eval_cap: int = 256  # points of the fixed subset the round loss is evaluated on
    seed: int = 0


class VehicleClient:
    """One vehicle holding standardised training data ``z`` (n, d), ``t`` (n,).

    ``model`` is a template (its structure and initial parameters θ₀); every call trains a
    fresh deep copy of it, so the client keeps no state between rounds (as a stateless
    Flower client) and one template can serve several clients.
    """

    def __init__(self, vehicle: str, model, z: np.ndarray, t: np.ndarray, settings: ClientSettings):
        z = np.asarray(z, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        if z.ndim != 2 or t.ndim != 1 or len(z) != len(t) or len(t) == 0:
            raise ValueError(f"vehicle {vehicle}: need z (n, d) and t (n,) with n > 0, got {z.shape} and {t.shape}")
        self.vehicle = vehicle
        self.model = copy.deepcopy(model)
        self.z = z
        self.t = t
        self.settings = settings

    @property
    def num_examples(self) -> int:
        return int(len(self.t))

    def _seed(self, round_index: int, phase: str) -> int:
        return stream_seed(self.settings.seed, self.vehicle, round_index, phase)

    def fit(self, global_params: dict[str, np.ndarray], round_index: int) -> Reply:
        """Start from θ̂, run U local minibatch steps, return the parameters and N_v."""
        model = copy.deepcopy(self.model)
        model.set_shared(global_params)
        loss_at_global = evaluation_loss(model, self.z, self.t, self.settings.eval_cap)
        losses = sgd_steps(
            model, self.z, self.t, self.settings.local_steps, self.settings.sgd, self._seed(round_index, "fit")
        )
        return Reply(
            vehicle=self.vehicle,
            params={k: np.array(v, dtype=np.float64, copy=True) for k, v in model.get_shared().items()},
            num_examples=self.num_examples,
            metrics={"loss_at_global": loss_at_global, "train_loss": float(np.mean(losses))},
        )

    def train_local(self, rounds: int, initial: dict[str, np.ndarray] | None = None):
        """The ``local`` baseline: Alg. 2 on own data only, same schedule as the federation.

        ``rounds`` blocks of U steps (optimiser restarted each block, the same minibatch
        seeds as :meth:`fit`), so a one-vehicle federation reproduces it exactly and any
        difference between methods comes from sharing alone. Returns a conditioned model.
        """
        model = copy.deepcopy(self.model)
        if initial is not None:
            model.set_shared(initial)
        for r in range(rounds):
            sgd_steps(model, self.z, self.t, self.settings.local_steps, self.settings.sgd, self._seed(r, "fit"))
        model.condition(self.z, self.t)
        return model

    def personalize(self, global_params: dict[str, np.ndarray]):
        """Eq. 8 (sign corrected): from θ̂ minimise L(θ) + ω‖θ − θ̂‖² on own data.

        Runs ``personalization_steps`` minibatch steps; returns a model conditioned on the
        vehicle's own data.
        """
        model = copy.deepcopy(self.model)
        model.set_shared(global_params)
        sgd_steps(
            model,
            self.z,
            self.t,
            self.settings.personalization_steps,
            self.settings.sgd,
            self._seed(0, "personalize"),
            anchor=global_params,
            omega=self.settings.omega,
        )
        model.condition(self.z, self.t)
        return model

    def conditioned(self, params: dict[str, np.ndarray]):
        """A model with the given parameters that predicts from this vehicle's own data."""
        model = copy.deepcopy(self.model)
        model.set_shared(params)
        model.condition(self.z, self.t)
        return model
