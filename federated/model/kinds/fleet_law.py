"""A fleet prior for the Eq. 1-2 law, calibrated inside the federation, and personalization toward it.

Each car v calibrates its law on its own training files (θ_v, :func:`sim.recorded.calibration.calibrate`)
and sends only φ_v = log(θ_v + SHIFT) (:func:`sim.recorded.calibration.to_space`; k_s, k_v, τ*, δ*, τ_a).
The server averages once with the FedAvg weights α_v = n_v / Σ_u n_u (n_v: the car's training
steps):

    φ̄ = Σ_v α_v·φ_v,   θ̄ = exp(φ̄) − SHIFT                    (``federated_calibrated``: θ̄ for every car)

and every car refits on its own files with the personalization penalty

    θ_v(ω) = argmin ½·mean[(v − v_rec)² + w_gap²·(gap − gap_rec)²] + ω·‖φ − φ̄‖²   (``personalized_calibrated``)

ω ((m/s)²) is one fleet value chosen on training files only (:func:`omega_table`,
:func:`choose_omega`): two folds per car (:func:`federated.model.folds.training_folds` with ``parts=2``: its training files alternately
held out, even vs odd in sorted order; a single-file car: the file's halves); the car's own law is
refitted on the fold's training files, the fold's prior φ̄ is the FedAvg of the other cars'
training laws and that fold law, the car is personalized with each ω of the grid and rolled
out in 60 s windows of the held-out files (two folds, not one per file: for time).
:func:`choose_omega` picks one ω from the medians over cars (ω = 0 is the car's own law,
ω = inf the fleet law θ̄).
What a fold does not hold out: the other cars' laws were fitted on their training files,
which may hold the same recording (the same platoon run) as the held-out file, and the fold
fits start from the car's law on all its training files (warm starts, for time). Test files
are never read here.
"""
from __future__ import annotations

import statistics
from collections.abc import Mapping, Sequence

import numpy as np

from sim.recorded.calibration import PARAMS, WINDOW, calibrate, from_space, params_of, score, to_space, vehicle_class  # noqa: F401 (PARAMS: fleet_law.PARAMS)

from federated.data import VehicleData
from federated.model.kinds.physics_model import PhysicsDriverModel, one_step_residual
from federated.model.folds import training_folds

#: candidate personalization weights ω, (m/s)²; inf = the fleet law itself
OMEGAS = (0.0, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1, float("inf"))
LAG_INDEX = 5


def fleet_prior(thetas: Mapping[str, Sequence[float]], weights: Mapping[str, float]) -> np.ndarray:
    """θ̄ (6,) = exp(Σ_v α_v·φ_v) − SHIFT, α_v = weights[v]/Σ weights."""
    cars = sorted(thetas)
    w = np.array([float(weights[c]) for c in cars])
    if (w < 0).any() or w.sum() <= 0:
        raise ValueError(f"fleet prior weights must be >= 0 with a positive sum, got {dict(zip(cars, w))}")
    alpha = w / w.sum()
    th = np.array([np.asarray(thetas[c], dtype=np.float64) for c in cars])
    return from_space(alpha @ to_space(th))


def _model(name: str, theta: np.ndarray, trajs: Sequence, dt: float, lag: bool) -> PhysicsDriverModel:
    model = PhysicsDriverModel(vehicle_class(name, theta, lag), dt)
    model.residual_std = float(np.std(one_step_residual(model, trajs)))
    return model


def personalize(name: str, trajs: Sequence, dt: float, prior: np.ndarray, omega: float, *, lag: bool = True,
                init: Sequence[Sequence[float]] = (), seed: int = 0) -> PhysicsDriverModel:
    """The car's law refitted toward θ̄ with weight ω (inf: θ̄ itself), from the best of θ̄ and ``init`` (one refinement)."""
    if np.isinf(omega):
        return _model(name, np.asarray(prior, dtype=np.float64), trajs, dt, lag)
    cal = calibrate(list(trajs), dt, name=name, lag=lag, starts=1, seed=seed, prior=prior, prior_weight=omega,
                    candidates=0, init=init)
    return _model(name, params_of(cal.vehicle_class), trajs, dt, lag)


def omega_table(vehicles: Mapping[str, VehicleData], laws: Mapping[str, PhysicsDriverModel], dt: float,
                omegas: Sequence[float] = OMEGAS, *, lag: bool = True, seed: int = 0) -> dict[str, dict[float, dict]]:
    """car → ω → pooled fold scores {"speed_rmse", "gap_rmse", "crashes", "rollouts"} on its training files."""
    weights = {c: sum(t.speed.size - 1 for t in vd.train.values()) for c, vd in vehicles.items()}
    thetas = {c: params_of(m.vehicle_class) for c, m in laws.items()}
    out = {}
    for car in sorted(vehicles):
        runs: dict[float, list] = {w: [] for w in omegas}
        for _, train, held in training_folds(vehicles[car], parts=2):
            own = calibrate(train, dt, name=car, lag=lag, starts=1, seed=seed, candidates=0,
                            init=[thetas[car]])  # warm start: the car's law on all its training files
            n_fold = sum(t.speed.size - 1 for t in train)
            prior = fleet_prior({**thetas, car: params_of(own.vehicle_class)}, {**weights, car: n_fold})
            prev = params_of(own.vehicle_class)
            for w in omegas:
                vc = own.vehicle_class if w == 0 else personalize(car, train, dt, prior, w, lag=lag, init=[prev],
                                                                  seed=seed).vehicle_class
                prev = params_of(vc)  # the ω path: warm start from the previous ω
                runs[w].append(score(vc, held, dt, WINDOW))
        out[car] = {w: pooled_scores(r) for w, r in runs.items()}
    return out


def pooled_scores(scores: Sequence) -> dict:
    """Pool sim.recorded.calibration.Scores of several folds (RMSEs weighted by samples)."""
    n = np.array([s.samples for s in scores], dtype=np.float64)
    sp = float(np.sqrt(np.sum(n * np.array([s.speed_rmse for s in scores]) ** 2) / n.sum()))
    gp = float(np.sqrt(np.sum(n * np.array([s.gap_rmse for s in scores]) ** 2) / n.sum()))
    return {"speed_rmse": sp, "gap_rmse": gp, "crashes": int(sum(s.crashes for s in scores)),
            "rollouts": int(sum(s.rollouts for s in scores))}


def choose_omega(table: Mapping[str, Mapping[float, dict]], gap_tolerance: float = 0.10) -> float:
    """One fleet ω from the cars' fold tables: over the medians across cars, the ω with the lowest
    speed RMSE among those with no more fold crashes (summed over cars) than ω = 0 and a gap RMSE
    within ``gap_tolerance`` of ω = 0's (ω = 0 when none beats it)."""
    omegas = sorted(next(iter(table.values())))
    med = {w: {"speed_rmse": statistics.median(t[w]["speed_rmse"] for t in table.values()),
               "gap_rmse": statistics.median(t[w]["gap_rmse"] for t in table.values()),
               "crashes": sum(t[w]["crashes"] for t in table.values())} for w in omegas}
    base = med[omegas[0]]
    ok = [w for w in omegas if med[w]["crashes"] <= base["crashes"]
          and med[w]["gap_rmse"] <= (1.0 + gap_tolerance) * base["gap_rmse"]]
    return min(ok, key=lambda w: (med[w]["speed_rmse"], w))


def fleet_laws(vehicles: Mapping[str, VehicleData], laws: Mapping[str, PhysicsDriverModel], dt: float, omega: float,
               *, lag: bool = True, seed: int = 0) -> tuple[np.ndarray, dict, dict]:
    """(θ̄, {car: federated_calibrated model}, {car: personalized_calibrated model}) on all training files."""
    weights = {c: sum(t.speed.size - 1 for t in vd.train.values()) for c, vd in vehicles.items()}
    prior = fleet_prior({c: params_of(m.vehicle_class) for c, m in laws.items()}, weights)
    fed, pers = {}, {}
    for car in sorted(vehicles):
        trajs = vehicles[car].train_trajectories()
        fed[car] = personalize(car, trajs, dt, prior, float("inf"), lag=lag)
        pers[car] = laws[car] if omega == 0 else personalize(car, trajs, dt, prior, omega, lag=lag,
                                                             init=[params_of(laws[car].vehicle_class)], seed=seed)
    return prior, fed, pers
