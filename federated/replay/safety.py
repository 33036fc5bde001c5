"""Safety metrics of one closed-loop run: minimum gap, minimum TTC, collisions, jerk (SI units)."""
from __future__ import annotations

from typing import Any

import numpy as np

from sim.sumo.engine import Trajectory

from federated.model.evaluation.scoring import rmse


def min_time_to_collision(gap: np.ndarray, speed: np.ndarray, leader_speed: np.ndarray) -> float | None:
    """min over closing steps of max(gap, 0)/(v − v_leader) (s); None if never closing."""
    closing = np.asarray(speed, dtype=float) - np.asarray(leader_speed, dtype=float)
    mask = closing > 1e-9
    if not mask.any():
        return None
    return float(np.min(np.maximum(np.asarray(gap, dtype=float)[mask], 0.0) / closing[mask]))


def max_abs_jerk(speed: np.ndarray, dt: float) -> float:
    """max |v[k+1] − 2v[k] + v[k−1]|/dt² (m/s³)."""
    v = np.asarray(speed, dtype=float)
    if v.size < 3:
        return 0.0
    return float(np.max(np.abs(np.diff(v, n=2))) / dt**2)


def safety_metrics(traj: Trajectory, i: int = 0) -> dict[str, Any]:
    """min gap, min TTC, collisions, max |jerk| of follower ``i`` of a run.

    TTC and jerk cover the steps up to the first collision (after it the vehicle is a
    wreck, see :class:`WreckStop`); the minimum gap covers the whole run.
    """
    name = traj.follower_names[i]
    onsets = [c.time for c in traj.collisions if c.vehicle == name]
    end = traj.time.size if not onsets else int(round(min(onsets) / traj.step_length)) + 1
    return {
        "min_gap": float(traj.gap[:, i].min()),
        "min_ttc": min_time_to_collision(traj.gap[:end, i], traj.speed[:end, i], traj.predecessor_speed(i)[:end]),
        "collisions": len(onsets),
        "first_collision": min(onsets) if onsets else None,
        "max_abs_jerk": max_abs_jerk(traj.speed[:end, i], traj.step_length),
    }


def replay_metrics(replay: Trajectory, truth: Trajectory) -> dict[str, Any]:
    """Speed and gap RMSE against the truth run, plus the replay's own safety metrics."""
    return {
        "speed_rmse": rmse(replay.speed[:, 0], truth.speed[:, 0]),
        "gap_rmse": rmse(replay.gap[:, 0], truth.gap[:, 0]),
        **safety_metrics(replay),
    }
