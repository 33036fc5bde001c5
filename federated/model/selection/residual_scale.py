"""Choosing the residual scale c_r of a physics-mean GP on training data only, by rollouts.

For a trained model (its GP record θ fixed) and each candidate c_r (``[model] residual_scales``),
every fold holds out one of the car's training files: the residual GP is conditioned on the car's
other training files only and rolled out (:mod:`federated.model.evaluation.recorded_scoring`) in
60 s windows of the held-out file, each from the recorded state. The fold scores are
pooled per c_r: speed RMSE (m/s), gap RMSE (m), crashes (windows whose gap went below 0).
A car with a single training file is split into folds at the middle of each segment (first
halves vs second halves). Test files are never read here.

What the fold does not hold out: θ (trained on all training files) and the car's law
(calibrated on all training files) have seen the held-out file; only the posterior mean's
conditioning set has not. Both biases favour c_r = 0 (the law fits the held-out file in
sample), so the chosen c_r is conservative. For ``pooled`` the folds condition on the
car's own other files, not on the pool its final model conditions on.

:func:`choose` picks, among the c_r without a crash whose gap RMSE is within
``gap_tolerance`` (10 %) of the law's (c_r = 0), the one with the lowest speed RMSE (c_r = 0
when none qualifies); per car, or (``fleet``) one c_r for every car by the median over cars.
"""
from __future__ import annotations

import statistics
from collections.abc import Sequence

import numpy as np

from sim.recorded.calibration import WINDOW, windows

from sim.datasets.trace import Trace

from federated.data import VehicleData
from federated.model.features import inputs_from_state, training_pairs
from federated.model.folds import training_folds
from federated.model.evaluation.recorded_scoring import batched_rollout, pooled_scores

def _arrays(model, trajs: Sequence[Trace]) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = zip(*(training_pairs(model.features, t, t.step_length) for t in trajs))
    return model.features.standardize_x(np.concatenate(xs)), model.features.standardize_y(np.concatenate(ys))


def scale_table(model, vehicle: VehicleData, dt: float, scales: Sequence[float],
                window: float = WINDOW) -> dict[float, dict]:
    """c_r → pooled fold scores {"speed_rmse", "gap_rmse", "crashes", "rollouts"} on the car's training files."""
    return scale_tables({"": model}, vehicle, dt, scales, window)[""]


def scale_tables(models: dict, vehicle: VehicleData, dt: float, scales: Sequence[float],
                 window: float = WINDOW) -> dict[str, dict[float, dict]]:
    """:func:`scale_table` of several models of one car (name → model), each fold's rollouts of every
    (model, c_r, window) stepped as one batch. Models of one car read the same inputs, so a step
    builds the inputs once; each model's law and residual run on its own block of rows, the calls
    of its own :func:`scale_table` (its numbers do not depend on the others). Stepping the 8 GP
    methods of a car together takes the Python cost of a rollout step once, not 8 times."""
    names = list(models)
    features = {models[n].features for n in names}
    if len(features) != 1:
        raise ValueError(f"scale_tables needs models of one feature spec, got {len(features)}")
    feats = features.pop()
    runs: dict[str, dict[float, list]] = {n: {c: [] for c in scales} for n in names}
    for _, train, held in training_folds(vehicle):
        ms = []
        for n in names:
            m = models[n].with_law(models[n].law)
            m.condition(*_arrays(m, train))
            ms.append(m)
        pieces = windows(held, window, dt)
        block = len(scales) * len(pieces)
        cs = np.repeat(np.asarray(scales, dtype=np.float64), len(pieces))

        def accel(**state):
            z = feats.standardize_x(inputs_from_state(feats, **state))
            out = np.empty(z.shape[0])
            for i, m in enumerate(ms):
                zi = z[i * block:(i + 1) * block]
                out[i * block:(i + 1) * block] = m.law_mean(zi) + cs * m.residual_standardized(zi)
            return feats.unstandardize_y(out)

        got = batched_rollout(accel, [p for _ in ms for _ in scales for p in pieces], dt)
        for i, n in enumerate(names):
            for j, c in enumerate(scales):
                start = i * block + j * len(pieces)
                runs[n][c].extend(got[start:start + len(pieces)])
    return {n: {c: pooled_scores(r) for c, r in runs[n].items()} for n in names}


def pick(table: dict[float, dict], gap_tolerance: float = 0.10) -> float:
    """The admissible c_r with the lowest speed RMSE (see the module docstring)."""
    base = table[min(table)]["gap_rmse"]
    ok = [c for c, s in table.items() if s["crashes"] == 0 and s["gap_rmse"] <= (1.0 + gap_tolerance) * base]
    return min(ok, key=lambda c: (table[c]["speed_rmse"], c)) if ok else min(table)


def choose(tables: dict[str, dict[float, dict]], mode: str, gap_tolerance: float = 0.10) -> dict[str, float]:
    """car → c_r: ``per_car`` (each car's own table) or ``fleet`` (one c_r: medians over cars, then :func:`pick`)."""
    if mode == "per_car":
        return {car: pick(t, gap_tolerance) for car, t in tables.items()}
    if mode != "fleet":
        raise ValueError(f"residual scale mode must be per_car or fleet, got {mode!r}")
    scales = sorted(next(iter(tables.values())))
    med = {c: {"speed_rmse": statistics.median(t[c]["speed_rmse"] for t in tables.values()),
               "gap_rmse": statistics.median(t[c]["gap_rmse"] for t in tables.values()),
               "crashes": sum(t[c]["crashes"] for t in tables.values())} for c in scales}
    c = pick(med, gap_tolerance)
    return {car: c for car in tables}
