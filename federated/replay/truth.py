"""The true controller of a replayed vehicle, whatever steps it: Eq. 1-2 or SUMO's own model.

- An Eq. 1-2 class (:class:`sim.config.experiment.VehicleClass`) is re-driven through
  :class:`sim.sumo.controllers.LinearACC` by :func:`sim.sumo.engine.simulate` with the dataset's
  noise seed, starting at its equilibrium gap d* = v₀·τ* + δ*.
- A native class (:class:`sim.sumo.native.NativeClass`, ``model = "sumo"``) is stepped by SUMO
  itself through :func:`sim.sumo.batch.run_batch` (a run of one), inserted where the dataset
  inserted it, minGap + τ·v₀ + 2 m behind the leader: the truth run is the recorded run.

The learned model's replay starts from the same gap (:func:`start_gap`). A native class
has no transfer function: its string stability is the empirical platoon alone
(:func:`native_platoon`, SUMO stepping every follower).
"""
from __future__ import annotations

import numpy as np

from sim.sumo.batch import Member, Run, run_batch
from sim.sumo.engine import Trajectory
from sim.sumo.native import NativeClass
from sim.stability import EMPIRICAL_TOLERANCE, PLATOON_SIZE


def is_native(vehicle_class) -> bool:
    return isinstance(vehicle_class, NativeClass)


def start_gap(vehicle_class, speed: float) -> float:
    """Initial bumper-to-bumper gap (m) at leader speed ``speed`` (m/s), as the dataset started."""
    if is_native(vehicle_class):
        return float(vehicle_class.initial_gap(float(speed)))
    return float(vehicle_class.equilibrium_gap(float(speed)))


def native_run(leader: np.ndarray, vehicle: str, vehicle_class: NativeClass, dt: float, seed: int) -> Trajectory:
    """One native follower behind ``leader`` (m/s per step), stepped by SUMO (``run_batch``)."""
    return run_batch([Run(vehicle, np.asarray(leader, dtype=float), (Member(vehicle, vehicle_class, seed),))],
                     step_length=dt, seed=seed)[0]


def native_platoon(leader: np.ndarray, vehicle_class: NativeClass, *, step_length: float, measure_from: int,
                   followers: int = PLATOON_SIZE, seed: int = 0, tolerance: float = EMPIRICAL_TOLERANCE) -> dict:
    """Empirical string stability of ``followers`` copies of a native class (SUMO steps them all).

    The same measure as :func:`sim.stability.empirical_string_stability`: amplitude of a
    vehicle = max_{t ≥ t₀} |v(t) − v(t₀)|, ratio = last follower / leader. A collision
    raises in the batched harness, so it never reaches here as a result: ``collisions`` is 0.
    """
    members = tuple(Member(f"p{i + 1}", vehicle_class, seed) for i in range(followers))
    traj = run_batch([Run("platoon", np.asarray(leader, dtype=float), members)], step_length=step_length, seed=seed)[0]
    lead = traj.leader_speed[measure_from:]
    leader_amplitude = float(np.max(np.abs(lead - lead[0])))
    speed = traj.speed[measure_from:]
    amplitudes = np.max(np.abs(speed - speed[0]), axis=0)
    ratio = float(amplitudes[-1] / leader_amplitude)
    return {"amplitude_ratio": ratio, "leader_amplitude": leader_amplitude,
            "amplitudes": [float(a) for a in amplitudes], "string_stable": bool(ratio <= 1.0 + tolerance),
            "collisions": 0, "collided": 0, "min_gap": float(traj.gap.min())}
