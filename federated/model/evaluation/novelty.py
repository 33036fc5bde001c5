"""Familiar vs novel test rows: does a one-step input lie near the vehicle's training data?

A GP is chosen as a driver model because it says how sure it is, so that a safety engineer
can tell a model's known territory from its guesses. This module draws that line from the
vehicle's training data alone, the same line for every method, so the scores can be split
by it (metrics.json ``uncertainty.<method>.<vehicle>.<scenario>.novelty``):

- coordinates: the one-step input rows x of :func:`~federated.model.features.training_pairs`,
  standardised by the feature spec's fixed physical scales (``standardize_x``; the same for
  every method of an experiment);
- reference: all the vehicle's training rows;
- threshold d* (standardised units): the :data:`QUANTILE` quantile of the nearest-neighbour
  distance from each row of a held-out training file to the other training files' rows, over
  the folds of :func:`federated.model.folds.training_folds` (one training file held out a
  fold; a vehicle with one file, its first vs second halves; at most :data:`QUERY_ROWS`
  held-out rows a fold, evenly spaced): how far the rows of a *new* training file
  typically lie from the rest;
- a test row is **novel** when its nearest training row is further than d*, else familiar.

Test data are never read to fit d*; they are only classified by it. A model that knows its
territory keeps its coverage on the novel rows by widening its intervals there; one whose
coverage drops on them guesses without saying so.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from federated.data import VehicleData
from federated.model.features import FeatureSpec, training_pairs
from federated.model.folds import training_folds

QUERY_ROWS = 5000  # held-out rows a fold whose nearest-neighbour distance enters d*, evenly spaced
QUANTILE = 0.99  # of the held-out folds' nearest-neighbour distances: the novelty threshold d*


def _rows(features: FeatureSpec, trajs) -> np.ndarray:
    xs = [training_pairs(features, t, t.step_length)[0] for t in trajs]
    xs = [x for x in xs if len(x)]
    return features.standardize_x(np.concatenate(xs)) if xs else np.empty((0, features.dim))


def _thin(z: np.ndarray, cap: int = QUERY_ROWS) -> np.ndarray:
    if len(z) <= cap:
        return z
    return z[np.unique(np.round(np.linspace(0, len(z) - 1, cap)).astype(np.int64))]


@dataclass(frozen=True)
class Novelty:
    """The line between familiar and novel inputs of one vehicle (module docstring)."""

    threshold: float  # d*, standardised units
    reference: np.ndarray  # (N, d) standardised training rows
    features: FeatureSpec

    def __post_init__(self) -> None:
        object.__setattr__(self, "_tree", cKDTree(self.reference))

    def novel(self, x_raw: np.ndarray) -> np.ndarray:
        """Boolean (n,): the raw input rows whose nearest training row is further than d*."""
        z = self.features.standardize_x(np.atleast_2d(np.asarray(x_raw, dtype=np.float64)))
        if not len(z):
            return np.zeros(0, dtype=bool)
        distance, _ = self._tree.query(z, k=1)
        return distance > self.threshold


def fit_novelty(features: FeatureSpec, vehicle: VehicleData) -> Novelty | None:
    """d* and the reference set from ``vehicle``'s training trajectories only; None without enough training rows."""
    reference = _rows(features, [t for ts in vehicle.segments("train").values() for t in ts])
    distances = []
    for _, rest, held in training_folds(vehicle):
        ref, query = _rows(features, rest), _thin(_rows(features, held))
        if len(ref) and len(query):
            distances.append(cKDTree(ref).query(query, k=1)[0])
    if not len(reference) or not distances:
        return None
    return Novelty(float(np.quantile(np.concatenate(distances), QUANTILE)), reference, features)
