"""Open-loop rollout of an acceleration model along a recorded leader trajectory.

The model's own speed and gap are fed back step by step; the leader follows its
recording. Per step k (dt s), with a_k = accel_fn(state_k):

    v[k+1]   = max(0, v[k] + a_k·dt)                          (a vehicle does not reverse)
    gap[k+1] = gap[k] + dt·((vL[k] + vL[k+1]) − (v[k] + v[k+1])) / 2     (trapezoid rule,
               SUMO's ballistic position update, as sim.engine integrates positions)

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
    vl = np.asarray(leader_speed, dtype=np.float64)
    al = np.asarray(leader_accel, dtype=np.float64)
    steps = vl.size
    speed = np.empty(steps)
    gap = np.empty(steps)
    accel = np.empty(steps)
    speed[0], gap[0], a_prev = float(speed0), float(gap0), float(accel0)
    first_collision = None
    for k in range(steps - 1):
        a = float(
            np.asarray(
                accel_fn(
                    gap=gap[k : k + 1],
                    speed=speed[k : k + 1],
                    leader_speed=vl[k : k + 1],
                    accel=np.array([a_prev]),
                    leader_accel=al[k : k + 1],
                )
            ).reshape(-1)[0]
        )
        v_next = max(0.0, speed[k] + a * dt)
        accel[k] = (v_next - speed[k]) / dt
        speed[k + 1] = v_next
        gap[k + 1] = gap[k] + dt * ((vl[k] + vl[k + 1]) - (speed[k] + v_next)) / 2.0
        if first_collision is None and gap[k + 1] < 0.0:
            first_collision = (k + 1) * dt
        a_prev = accel[k]
    accel[-1] = accel[-2] if steps > 1 else 0.0
    return RolloutResult(speed=speed, gap=gap, accel=accel, first_collision=first_collision)
