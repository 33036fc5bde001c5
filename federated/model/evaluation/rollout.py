"""Open-loop rollout of an acceleration model along a recorded leader trajectory.

The model's own speed and gap are fed back step by step; the leader follows its
recording. Per step k (dt s), with a_k = accel_fn(state_k):

    v[k+1]   = max(0, v[k] + a_k·dt)                          (a vehicle does not reverse)
    gap[k+1] = gap[k] + dt·((vL[k] + vL[k+1]) − (v[k] + v[k+1])) / 2     (trapezoid rule,
               SUMO's ballistic position update, as sim.sumo.engine integrates positions)

This is how a dynamic driver model is scored (speed RMSE against the recorded follower),
never one-step-ahead. ``accel_fn`` takes keyword arrays of shape (1,) — ``gap, speed,
leader_speed, accel, leader_accel`` — and returns the acceleration (m/s²) over the step,
the signature of ``GPDriverModel.accel_command``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RolloutResult:
    speed: np.ndarray  # m/s, (T,)
    gap: np.ndarray  # m, (T,)
    accel: np.ndarray  # m/s^2 applied over each step, (T,) (last entry repeats)
    first_collision: float | None  # s, first time the gap went below 0, if ever


def feedback_rollout(accel_at: Callable[..., np.ndarray], vl: np.ndarray, al: np.ndarray, dt: float,
                     speed: np.ndarray, gap: np.ndarray, a_prev: np.ndarray) -> None:
    """The one rollout kernel: fill rows 1..T-1 of ``speed`` and ``gap`` (T, n) from row 0 in place.

    Each step k, ``a = accel_at(k, gap_k, speed_k, leader_speed_k, accel_prev, leader_accel_k)``
    ((n,) arrays in, (n,) m/s² out: a model's mean, or a mean plus a drawn deviation), then the
    update of the module docstring. ``vl``, ``al``: the leader's speed and acceleration, (T,) (one
    leader for every column) or (T, n); ``a_prev`` (n,): the applied acceleration before row 0.
    The mean rollouts (:func:`open_loop_rollout`, ``recorded_scoring.batched_rollout``) and the
    sampled ones (``sampled_rollout.feedback_loop``) all step here.
    """
    vl_sum = vl[:-1] + vl[1:]
    for k in range(speed.shape[0] - 1):
        a = accel_at(k, gap[k], speed[k], vl[k], a_prev, al[k])
        v_next = np.maximum(0.0, speed[k] + a * dt, out=speed[k + 1])
        a_prev = (v_next - speed[k]) / dt
        gap[k + 1] = gap[k] + dt * (vl_sum[k] - (speed[k] + v_next)) / 2.0


def mean_step(accel_fn: Callable[..., np.ndarray], n: int) -> Callable[..., np.ndarray]:
    """``accel_at`` of :func:`feedback_rollout` for a deterministic ``accel_fn(gap=, speed=, leader_speed=,
    accel=, leader_accel=)`` over n columns (a model's ``accel_command``)."""
    def accel_at(k, gap, speed, leader_speed, accel, leader_accel):
        return np.asarray(accel_fn(gap=gap, speed=speed, leader_speed=leader_speed, accel=accel,
                                   leader_accel=leader_accel), dtype=np.float64).reshape(n)
    return accel_at


def open_loop_rollout(
    accel_fn: Callable[..., np.ndarray],
    leader_speed: np.ndarray,
    leader_accel: np.ndarray,
    dt: float,
    speed0: float,
    gap0: float,
    accel0: float = 0.0,
) -> RolloutResult:
    """Roll ``accel_fn`` out along the leader's recorded speed (and its per-step acceleration)."""
    vl = np.asarray(leader_speed, dtype=np.float64).reshape(-1, 1)
    al = np.asarray(leader_accel, dtype=np.float64).reshape(-1, 1)
    steps = vl.shape[0]
    speed, gap = np.empty((steps, 1)), np.empty((steps, 1))
    speed[0], gap[0] = float(speed0), float(gap0)
    feedback_rollout(mean_step(accel_fn, 1), vl, al, dt, speed, gap, np.array([float(accel0)]))
    speed, gap = speed[:, 0], gap[:, 0]
    accel = np.empty(steps)
    accel[:-1] = (speed[1:] - speed[:-1]) / dt
    accel[-1] = accel[-2] if steps > 1 else 0.0
    crashed = np.flatnonzero(gap[1:] < 0.0)
    first_collision = float((crashed[0] + 1) * dt) if crashed.size else None
    return RolloutResult(speed=speed, gap=gap, accel=accel, first_collision=first_collision)
