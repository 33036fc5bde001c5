"""Fair tuning: a baseline's key hyperparameter chosen per experiment on training folds only.

A method option set to ``"folds"`` (``[methods.ditto] lam = "folds"``) is chosen from its
strategy's stated grid (the class's ``grid``, e.g. Ditto's λ ∈ {0.01, 0.1, 1}; IFCA's k only
up to the fleet's vehicles). For every value the method trains — its whole federation and
personalization, in-process — on each fold's training part of every vehicle's *training*
recordings (:func:`federated.model.folds.training_folds` with ``parts = 2``: fold f of every
vehicle at once) and is scored on the held-out part: the one-step NLPD of the held-out pairs,
averaged over the vehicles. The value of lowest mean fold score wins (a tie: the first of the
grid); the method then trains once with it on all the training data, and its test data are
scored once, as every method's. metrics.json keeps ``tuning.<method>``: the key, the grid,
every value's fold scores, the chosen value.

On Flower the nodes build their strategy from the experiment config: a ``"folds"`` option there
would reach them unchosen, so tuning runs with ``runner = "inprocess"``
(:func:`federated.config.folds_problem` says so when the config loads, as it refuses an empty grid).
"""
from __future__ import annotations

import math
from dataclasses import fields

import numpy as np

from federated import registry
from federated.data import ExperimentData, VehicleData
from federated.model.features import stacked_pairs
from federated.model.folds import training_folds

PARTS = 2  # folds per vehicle: its training recordings alternating (federated.model.folds)


def fold_data(data: ExperimentData, fold: int) -> tuple[ExperimentData, dict[str, list]]:
    """The experiment with every vehicle's training recordings reduced to fold ``fold``'s training part, and
    {vehicle: held-out trajectories}."""
    vehicles, held = {}, {}
    for name, vd in data.vehicles.items():
        _, train, out = training_folds(vd, PARTS)[fold]
        vehicles[name] = VehicleData(vd.vehicle, vd.class_name, {f"fold{i:03d}": t for i, t in enumerate(train)}, {})
        held[name] = out
    return ExperimentData(data.experiment, data.step_length, data.manifest, vehicles), held


def nlpd(model, features, trajectories) -> float:
    """Mean one-step negative log predictive density of the held-out pairs (standardised-free: physical units)."""
    x, y = stacked_pairs(features, trajectories)
    mean, var = model.predict_dist(x)
    var = np.maximum(var, 1e-12)
    return float(np.mean(0.5 * np.log(2.0 * math.pi * var) + (y - mean) ** 2 / (2.0 * var)))


def choose(trainer, spec: registry.MethodSpec) -> tuple[registry.MethodSpec, dict]:
    """``spec`` with each "folds" option chosen on ``trainer``'s training folds, and the record of every choice
    (``trainer``: a :class:`federated.pipelines.methods.Trainer`, whose ``train_on`` trains on a fold's data)."""
    record = {}
    vehicles = len(trainer.data.vehicles)
    folds = [fold_data(trainer.data, f) for f in range(PARTS)]
    for key in registry.folds_keys(spec):
        grid = registry.folds_grid(spec, key, vehicles)  # never empty: federated.config.folds_problem
        scores: dict[str, list[float]] = {}
        for value in grid:
            candidate = registry.with_options(spec, **{key: value})
            per_fold = []
            for data, held in folds:
                models = trainer.train_on(data, candidate)
                per_fold.append(float(np.mean([nlpd(models[v], trainer.setup.features, held[v]) for v in held])))
            scores[f"{value:g}"] = per_fold
        means = [float(np.mean(scores[f"{v:g}"])) for v in grid]
        best = grid[int(np.argmin(np.where(np.isfinite(means), means, np.inf)))]
        spec = registry.with_options(spec, **{key: best})
        record[key] = {"grid": list(grid), "fold_scores": scores, "score": "one-step NLPD, mean over vehicles",
                       "chosen": best}
    return spec, record


__all__ = ["PARTS", "choose", "fold_data", "nlpd"]
