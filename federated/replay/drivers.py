"""A saved model as the controller that drives it in SUMO.

- ``calibrated`` (a physics model, ``kind == "linear_acc"``, attribute ``vehicle_class``:
  a :class:`sim.config.experiment.VehicleClass`): Eq. 1-2 through ``sim.sumo.controllers.LinearACC``,
  the exact ZOH integration the calibration fitted (noise-free).
- every other model (a GP driver model): :class:`~federated.replay.learned_controller.LearnedController`.
"""
from __future__ import annotations

import numpy as np

from sim.sumo.controllers import LinearACC

from federated.replay.learned_controller import LearnedController

PHYSICS_KIND = "linear_acc"
PHYSICS_KINDS = (PHYSICS_KIND, "linear_acc_setting")  # + the law per headway setting (its fallback class here)


def is_physics(model) -> bool:
    """Whether ``model`` is a calibrated Eq. 1-2 class (driven by LinearACC), not a learned model."""
    return getattr(model, "kind", "gp") in PHYSICS_KINDS


def is_dynamic(model) -> bool:
    """A learned model with dynamics of its own (preset ``dynamic``): it can drive a platoon."""
    return not is_physics(model) and bool(model.features.dynamic)


def controller_for(model, seed: int = 0):
    """The controller that drives ``model`` (see the module docstring)."""
    if is_physics(model):
        return LinearACC(model.vehicle_class, seed=seed)
    return LearnedController(model)


def model_equilibrium_gap(model, speed: float, gaps: np.ndarray = np.linspace(0.5, 200.0, 800)) -> float | None:
    """Gap (m) at which a dynamic model holds ``speed`` behind a leader at ``speed``: â(gap) = 0.

    â is evaluated on a grid of gaps (Δv = 0, a = a_L = 0); the first change of sign from
    braking (â < 0) to accelerating is interpolated linearly. None if there is none.
    """
    n = gaps.size
    v = np.full(n, float(speed))
    a = np.asarray(model.accel_command(gap=gaps, speed=v, leader_speed=v, accel=np.zeros(n),
                                       leader_accel=np.zeros(n)), dtype=float)
    cross = np.flatnonzero((a[:-1] < 0.0) & (a[1:] >= 0.0))
    if not cross.size:
        return None
    i = int(cross[0])
    return float(gaps[i] - a[i] * (gaps[i + 1] - gaps[i]) / (a[i + 1] - a[i]))
