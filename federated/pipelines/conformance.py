"""What every model family must do, checked the same way for each (as scikit-learn's ``check_estimator``).

:func:`check_methods` trains methods of an experiment with the pipeline's own
:class:`~federated.pipelines.methods.Trainer` (what ``make train`` does) and puts every
vehicle's model of each through the checks a downstream stage relies on:

- **fit**: a model per vehicle, of a registered kind;
- **file**: ``save_model`` then ``load_model`` gives the same kind and the same predictive
  (mean and variance within rtol 1e-12) on the vehicle's training inputs;
- **predict**: ``predict_dist`` is finite with a variance ≥ 0, one value per row;
- **rollout**: an open-loop rollout along a test trajectory's recorded leader (the scoring's
  :func:`federated.model.evaluation.recorded_scoring.model_rollouts`) is finite (dynamic models);
- **replay**: the model drives a follower in SUMO behind the trajectory's leader through its
  controller (:func:`federated.replay.drivers.controller_for`) for the whole trajectory, with finite speeds.

A user runs it on a family of their own (docs/extending.md): a failed check raises
:class:`ConformanceError` naming the method, the vehicle and the check.
"""
from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sim.sumo.engine import Follower, simulate

from federated.config import TrainSetup
from federated.data import ExperimentData
from federated.model.driver_model import load_model, save_model
from federated.model.evaluation.recorded_scoring import model_rollouts
from federated.model.features import stacked_pairs
from federated.pipelines.methods import TrainOutcome, Trainer
from federated.replay.drivers import controller_for


class ConformanceError(AssertionError):
    """A model failed a check; the message names the method, the vehicle and the check."""


def _fail(method: str, vehicle: str, check: str, why: str) -> ConformanceError:
    return ConformanceError(f"method {method!r}, vehicle {vehicle!r}: {check}: {why}")


def check_model(method: str, vehicle: str, model, data, step_length: float, folder: Path) -> None:
    """The checks of the module docstring on one vehicle's model (``data``: its ``VehicleData``)."""
    x, _ = stacked_pairs(model.features, data.train_trajectories())
    mean, var = model.predict_dist(x)
    if np.shape(mean) != (len(x),) or np.shape(var) != (len(x),):
        raise _fail(method, vehicle, "predict", f"shapes {np.shape(mean)}, {np.shape(var)} for {len(x)} rows")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var >= 0)):
        raise _fail(method, vehicle, "predict", "a non-finite mean or a negative variance")
    path = folder / method / f"{vehicle}.pt"
    save_model(model, path, {"experiment": "conformance", "vehicle": vehicle, "method": method})
    back = load_model(path, {"vehicle": vehicle, "method": method})
    if back.kind != model.kind:
        raise _fail(method, vehicle, "file", f"kind {back.kind!r} read back, {model.kind!r} written")
    mean2, var2 = back.predict_dist(x)
    if not (np.allclose(mean2, mean, rtol=1e-12, atol=1e-12) and np.allclose(var2, var, rtol=1e-12, atol=1e-12)):
        raise _fail(method, vehicle, "file", "the model read back predicts otherwise than the one written")
    tests = [t for ts in data.segments("test").values() for t in ts] or data.train_trajectories()
    track = tests[0]
    if model.features.dynamic:
        run = model_rollouts(model, [track], step_length)[0]
        if not (np.all(np.isfinite(run.speed)) and np.all(np.isfinite(run.gap))):
            raise _fail(method, vehicle, "rollout", "non-finite speed or gap")
        follower = Follower(vehicle, controller_for(model), initial_gap=float(track.gap[0]),
                            initial_speed=float(track.speed[0]), initial_accel=float(track.accel[0]))
        replayed = simulate(track.leader_speed, [follower], step_length=step_length, on_collision="record")
        speed = replayed.follower(vehicle).speed
        if not np.all(np.isfinite(speed)) or len(speed) != track.rows:
            raise _fail(method, vehicle, "replay", f"{len(speed)} finite speeds of {track.rows} expected")


def check_methods(setup: TrainSetup, data: ExperimentData, methods: Sequence[str], laws: dict | None = None,
                  check: Sequence[str] | None = None) -> TrainOutcome:
    """Train ``methods`` (in table order; what they build on among them) and check every vehicle's model of
    ``check`` (default all of them); ``laws``: each car's calibrated law (a recorded experiment). Returns the
    outcome."""
    trainer = Trainer(setup, data, laws)
    outcome = trainer.run(TrainOutcome(), methods)
    with tempfile.TemporaryDirectory() as tmp:
        for method in (check if check is not None else methods):
            models = outcome.models.get(method)
            if not models:
                raise ConformanceError(f"method {method!r}: fit: no models trained")
            for vehicle, model in models.items():
                check_model(method, vehicle, model, data.vehicles[vehicle], data.step_length, Path(tmp))
    return outcome
