"""A saved model as the controller that drives it in SUMO.

- a model with a controller of its own (``model.controller(seed=)``: a law, e.g. the calibrated
  Eq. 1-2 class, which drives through ``sim.sumo.controllers.LinearACC``, the exact ZOH
  integration the calibration fitted): that controller;
- every other model (a learned one: the GP, a user's family): its predictions through
  :class:`~federated.replay.learned_controller.LearnedController` (many of them batched as one
  ``LearnedFleet`` by the replay).
"""
from __future__ import annotations

import numpy as np

from federated.replay.learned_controller import LearnedController

def is_physics(model) -> bool:
    """Whether ``model`` drives by a controller of its own (a law, ``model.controller``), not as a learned model."""
    return callable(getattr(model, "controller", None))


def is_dynamic(model) -> bool:
    """A learned model with dynamics of its own (preset ``dynamic``): it can drive a platoon."""
    return not is_physics(model) and bool(model.features.dynamic)


def controller_for(model, seed: int = 0):
    """The controller that drives ``model`` (see the module docstring)."""
    if is_physics(model):
        return model.controller(seed=seed)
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
