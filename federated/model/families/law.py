"""The calibrated-law family: each car's Eq. 1-2 law, fitted on its own training files, federated by its parameters.

A car's learner is its calibrated class (:class:`LawLearner`, a
:class:`~federated.model.kinds.physics_model.PhysicsDriverModel`) fitted by open-loop rollouts
(``sim.recorded.calibration.calibrate``; the experiment's ``[model] calibration_lag`` and
``calibration_starts``). Its shared record is φ = log(θ + SHIFT) of θ = (k_s, k_v, k_a, τ*, δ*, τ_a)
(``sim.recorded.calibration.to_space``), the space the fleet prior averages in; the fit is one-shot,
so its federation takes one round (FedAvg weights α_v = N_v/ΣN, N_v the car's training steps):

- ``local`` (``calibrated``): the car's own fit;
- ``fedavg`` (``federated_calibrated``): θ̄ = exp(Σ α_v φ_v) − SHIFT for every car;
- ``eq8`` (``personalized_calibrated``): the car refitted on its own files with the penalty
  ω·‖φ − φ̄‖², ω one fleet value chosen on training folds (:meth:`LawFamily.choose_weight`,
  :mod:`federated.model.kinds.fleet_law`; ω = 0 the car's own law, ω = inf θ̄).

A learner's ``condition`` sets its ``residual_std`` (m/s²) from its own training steps.
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np

from sim.recorded.calibration import PARAMS, from_space, params_of, to_space, vehicle_class

from federated.model.families.protocol import NoOptions, Family
from federated.model.kinds import fleet_law
from federated.model.kinds.physics_model import PhysicsDriverModel, calibrate_model, law_coefficients, one_step_residual

PHI = "phi"  # the shared record's one entry: φ (6,)
PHI_BOUND = 20.0  # |φ| a reply may have (θ + SHIFT within e^±20: far outside the calibration bounds)


class LawLearner(PhysicsDriverModel):
    """A car's calibrated law with the learner protocol: φ shared, refits toward a prior, its training steps kept.

    ``trajectories``: the car's training trajectories (its refits and residual_std read them);
    ``own``: θ of the car's own fit (Eq. 8 with ω = 0 returns it); ``lag``: whether the law has an actuator lag.
    """

    def __init__(self, law: PhysicsDriverModel, trajectories, lag: bool, seed: int = 0):
        super().__init__(law.vehicle_class, law.step_length, law.residual_std, law.features)
        self.trajectories = list(trajectories)
        self.lag = bool(lag)
        self.seed = int(seed)
        self.own = params_of(law.vehicle_class)

    def get_shared(self) -> dict[str, np.ndarray]:
        return {PHI: to_space(params_of(self.vehicle_class))}

    def set_shared(self, params: dict[str, np.ndarray]) -> None:
        self.set_theta(from_space(np.asarray(params[PHI], dtype=np.float64)))

    def set_theta(self, theta) -> None:
        self.vehicle_class = vehicle_class(self.vehicle_class.name, theta, self.lag)
        self.coefficients = law_coefficients(self.vehicle_class, self.step_length)

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return {PHI: (-PHI_BOUND, PHI_BOUND)}

    def condition(self, z=None, t=None) -> None:
        """residual_std: σ of the one-step acceleration residual on the car's own training steps."""
        self.residual_std = float(np.std(one_step_residual(self, self.trajectories)))

    def law(self) -> PhysicsDriverModel:
        """The plain calibrated model (what a model file holds)."""
        return PhysicsDriverModel(self.vehicle_class, self.step_length, self.residual_std, self.features)


class LawFamily(Family):
    """The calibrated Eq. 1-2 law (see the module docstring)."""

    name = "law"
    Options = NoOptions
    record_key: ClassVar[str] = "fleet_law"
    # Its personalization's ω is chosen on folds that need every car's fold fits in one place, and its
    # federation is one round of one-shot fits: it runs in the coordinator, whatever the runner.
    flower: ClassVar[bool] = False

    def problem(self) -> str | None:
        if getattr(self.setup, "prior", None) is None:
            return "the calibrated law fits recorded cars' trajectories: only an experiment on [recorded] data has it"
        return None

    @property
    def lag(self) -> bool:
        return self.setup.prior.calibration_lag

    def template(self, vehicle: str, data, step_length: float, law=None) -> LawLearner:
        """The car's law fitted on its own training trajectories only (``[model]`` calibration settings); ``law``:
        that fit, when the pipeline has made it already."""
        prior = self.setup.prior
        trajectories = data.train_trajectories()
        if law is None:
            law = calibrate_model(vehicle, trajectories, step_length, lag=prior.calibration_lag,
                                  starts=prior.calibration_starts, seed=self.setup.experiment.seed)
        return law if isinstance(law, LawLearner) else LawLearner(law, trajectories, self.lag, self.setup.experiment.seed)

    def rounds(self, rounds: int) -> int:
        return 1  # the fit is one-shot: a round's reply is the car's own fit, whatever θ̂ it started from

    def train(self, models, zs, ts, steps, sgd, seeds, names, anchors=None, weight=0.0) -> list:
        """Without anchors each car's own fit (nothing to step); with them the car refitted toward the anchor's θ̄
        with ω = ``weight`` (0: its own law, inf: θ̄ itself)."""
        for i, model in enumerate(models):
            if anchors is None or weight == 0.0:
                model.set_theta(model.own)
            elif np.isfinite(weight):
                prior = from_space(np.asarray(anchors[i][PHI], dtype=np.float64))
                refit = fleet_law.personalize(model.vehicle_class.name, model.trajectories, model.step_length, prior,
                                              weight, lag=model.lag, init=[model.own], seed=model.seed)
                model.set_theta(params_of(refit.vehicle_class))
        return [[] for _ in models]

    def losses(self, models, zs, ts, cap, names) -> list[float]:
        """Mean squared one-step acceleration residual ((m/s²)²) on each car's training steps."""
        return [float(np.mean(one_step_residual(m, m.trajectories) ** 2)) for m in models]

    def choose_weight(self, clients, params) -> tuple[float, dict]:
        """Eq. 8's ω for every car, one fleet value chosen on training folds (:func:`fleet_law.omega_table`,
        :func:`fleet_law.choose_omega`), and the record of the choice (metrics.json ``fleet_law``)."""
        vehicles = {c.vehicle: c.data for c in clients}
        laws = {c.vehicle: c.model for c in clients}
        dt = clients[0].model.step_length
        table = fleet_law.omega_table(vehicles, laws, dt, lag=self.lag, seed=self.setup.experiment.seed)
        omega = fleet_law.choose_omega(table)
        prior = from_space(np.asarray(params[PHI], dtype=np.float64))
        record = {"prior": dict(zip(PARAMS, prior.tolist())), "omega": omega, "omegas": list(fleet_law.OMEGAS),
                  "omega_folds": {c: {f"{w:g}": s for w, s in t.items()} for c, t in table.items()}}
        return omega, record

    @staticmethod
    def from_payload(payload: dict) -> PhysicsDriverModel:
        return PhysicsDriverModel.from_payload(payload)
