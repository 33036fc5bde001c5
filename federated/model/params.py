"""The one rule for a shared-parameter record: names, shapes, finite, inside the model's box.

Used where parameters arrive from outside: a vehicle's reply
(:func:`federated.federation.strategy.check_reply`) and a model file
(:func:`federated.model.driver_model.load_model`).
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def params_problem(params: Mapping, template: Mapping[str, np.ndarray],
                   bounds: Mapping[str, tuple[float, float]]) -> str | None:
    """Why ``params`` is not acceptable, or ``None``.

    ``template`` gives the expected names and shapes; ``bounds`` the plausible closed
    interval of each parameter's entries.
    """
    names, expected = set(params), set(template)
    if names != expected:
        missing, extra = sorted(expected - names), sorted(names - expected)
        return f"parameter names differ from the model's (missing {missing}, unexpected {extra})"
    for name in sorted(template):
        value = np.asarray(params[name])
        if value.shape != np.shape(template[name]):
            return f"parameter {name!r} has shape {value.shape}, expected {np.shape(template[name])}"
        if not np.issubdtype(value.dtype, np.number):
            return f"parameter {name!r} is not numeric ({value.dtype})"
        if not np.all(np.isfinite(value)):
            return f"parameter {name!r} has non-finite values (NaN/inf)"
        lo, hi = bounds[name]
        if np.any(value < lo) or np.any(value > hi):
            return f"parameter {name!r} out of range [{lo:g}, {hi:g}]: min {value.min():.4g}, max {value.max():.4g}"
    return None


def as_record(params: Mapping, template: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``params`` as float64 arrays with exactly ``template``'s names and shapes (else ValueError):
    what a model's ``set_shared`` stores."""
    if set(params) != set(template):
        raise ValueError(f"parameter names {sorted(params)} != expected {sorted(template)}")
    for k, v in params.items():
        if np.shape(v) != np.shape(template[k]):
            raise ValueError(f"parameter {k!r} has shape {np.shape(v)}, expected {np.shape(template[k])}")
    return {k: np.array(v, dtype=np.float64) for k, v in params.items()}
