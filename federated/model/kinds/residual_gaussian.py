"""A deterministic predictor made Gaussian by its training residuals (e.g. a calibrated physics law).

Given a mean function μ(x) (raw inputs (n, d) → target units, e.g. the Eq. 1-2 law with
fitted gains) and the training pairs (x_v, y_v) of its vehicle:

    σ² = (1/N) Σ_i (y_i − μ(x_i))²,     y | x ~ N(μ(x), σ²)      (homoscedastic, units²)

It is a Gaussian predictor in the sense of :mod:`federated.model.evaluation.uncertainty` (``features``
and ``predict_dist``), so it is scored, banded and plotted beside the GP models.

A ``calibrated`` physics baseline plugs in by being one: wrap its law,
``ResidualGaussian(features, lambda x: law_accel(coef, x, features.inputs), x_v, y_v)``
with (x_v, y_v) = ``training_pairs`` of the vehicle's *training* trajectories, and put
``{vehicle: that}`` under ``"calibrated"`` in the models dict that
``uncertainty.score_models`` receives (``TrainOutcome.models`` in ``make train``); or give
the baseline's own class ``features`` and ``predict_dist(x) -> (law mean, residual_std²)``.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from federated.model.features import FeatureSpec, inputs_from_state


class ResidualGaussian:
    """N(mean_fn(x), σ²) with σ² the mean squared residual of ``mean_fn`` on (x_train, y_train)."""

    def __init__(self, features: FeatureSpec, mean_fn: Callable[[np.ndarray], np.ndarray],
                 x_train: np.ndarray, y_train: np.ndarray, min_var: float = 1e-12):
        self.features = features
        self.mean_fn = mean_fn
        residual = np.asarray(y_train, dtype=np.float64) - np.asarray(mean_fn(np.atleast_2d(x_train)), dtype=np.float64)
        if residual.size == 0:
            raise ValueError("ResidualGaussian needs at least one training pair")
        self.residual_var = max(float(np.mean(residual**2)), min_var)

    def predict(self, x_raw: np.ndarray) -> np.ndarray:
        return np.asarray(self.mean_fn(np.atleast_2d(x_raw)), dtype=np.float64)

    def predict_dist(self, x_raw: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(mean, variance) in target units; the variance is σ² whether or not ``noise``."""
        mean = self.predict(x_raw)
        return mean, np.full(mean.shape, self.residual_var)

    def accel_command(self, **state: np.ndarray) -> np.ndarray:
        """Mean acceleration (m/s²) from follower-state arrays (dynamic presets), as a GP model's."""
        return self.predict(inputs_from_state(self.features, **state))
