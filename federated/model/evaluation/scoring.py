"""Offline scores of a driver model on a recorded test trajectory (speed RMSE, m/s).

- ``paper`` preset (a static leader speed → speed map): the model's speed prediction at
  every recorded leader speed.
- ``dynamic`` preset (acceleration from the state): the speed of an open-loop rollout
  along the recorded leader (:func:`federated.model.evaluation.rollout.open_loop_rollout`) from the
  recorded initial speed and gap. Never one-step-ahead.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sim.datasets.trace import Trace
from federated.model.evaluation.recorded_scoring import batched_rollout
from federated.model.evaluation.rollout import RolloutResult, open_loop_rollout
from federated.model.gp.lockstep import Lockstep


def rollout(model, traj: Trace) -> RolloutResult:
    """Open-loop rollout of a dynamic model along ``traj``'s leader from its recorded first state (speed, gap, accel)."""
    if not model.features.dynamic:
        raise ValueError(f"preset {model.features.preset!r} does not predict acceleration: nothing to roll out")
    return open_loop_rollout(
        model.accel_command, traj.leader_speed, traj.leader_accel, traj.step_length,
        speed0=float(traj.speed[0]), gap0=float(traj.gap[0]), accel0=float(traj.accel[0]),
    )


def predicted_speed(model, traj: Trace) -> np.ndarray:
    """The model's speed trace (m/s) on a recorded trajectory, one value per row."""
    if model.features.dynamic:
        return rollout(model, traj).speed
    if model.features.inputs != ("leader_speed",) or model.features.target != "speed":
        raise ValueError(f"cannot score preset {model.features.preset!r} inputs {model.features.inputs}")
    return model.predict(traj.leader_speed[:, None])


def predicted_speeds(pairs: Sequence[tuple]) -> list[np.ndarray]:
    """:func:`predicted_speed` of every (model, trajectory) pair, each equal to its own call.

    The dynamic pairs roll out together, one column each (``recorded_scoring.batched_rollout`` of a
    :class:`~federated.model.gp.lockstep.Lockstep` of their models), grouped by the inputs the
    models read and the trajectories' step length: one step of the loop for all of them, and the GP
    means of models with one conditioning-set shape in one stacked evaluation.
    """
    out: list = [None] * len(pairs)
    groups: dict[tuple, list[int]] = {}
    for j, (model, traj) in enumerate(pairs):
        if model.features.dynamic:
            groups.setdefault((tuple(model.features.inputs), float(traj.step_length)), []).append(j)
        else:
            out[j] = predicted_speed(model, traj)
    for (_, dt), idx in groups.items():
        runs = batched_rollout(Lockstep([pairs[j][0] for j in idx]).accel_command, [pairs[j][1] for j in idx], dt)
        for j, run in zip(idx, runs):
            out[j] = run.speed
    return out


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root-mean-square difference of two equal-length series (their units)."""
    return float(np.sqrt(np.mean((np.asarray(a, dtype=float) - np.asarray(b, dtype=float)) ** 2)))


def speed_rmse(model, traj: Trace) -> float:
    return rmse(predicted_speed(model, traj), traj.speed)
