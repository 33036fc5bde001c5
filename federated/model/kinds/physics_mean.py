"""A car's calibrated Eq. 1-2 law as a GP's fixed prior mean (:class:`LawMean`, a :class:`~federated.model.gp.means.FixedMean`).

In standardised coordinates (:mod:`federated.model.features`) with the dynamic target
t = (y − 0)/1, y the next-step acceleration (m/s²), the law of a car
(:func:`federated.model.kinds.physics_model.law_coefficients`) is affine:

    m_v(z) = b₀ + bᵀz

fixed and **never shared** (each car its own calibration). A
:class:`~federated.model.kinds.gp_driver.GPDriverModel` with ``law_prior=LawMean(...)`` is a GP on the
residual t − m_v(z) (the model, c_r and the predictive variance are described there and in
:mod:`federated.model.gp.means`). With no law (``law`` None) m_v = 0: the plain GP of a recorded
experiment, whose noise term is the in-sample σ_u² like every law-prior model's.
"""
from __future__ import annotations

import numpy as np
import torch

from sim.config.experiment import VehicleClass

from federated.model.features import FeatureSpec
from federated.model.gp.means import RESIDUAL_VARIANCES, FixedMean  # noqa: F401 (RESIDUAL_VARIANCES: physics_mean's)
from federated.model.kinds.physics_model import PhysicsDriverModel, law_coefficients


def standardized_law(features: FeatureSpec, vc: VehicleClass | None, dt: float) -> tuple[float, np.ndarray]:
    """(b₀, b) with m_v(z) = b₀ + bᵀz in the spec's standardised coordinates (zeros for ``vc`` None)."""
    b0, b = 0.0, np.zeros(features.dim)
    if vc is not None:
        coef = law_coefficients(vc, dt)
        b0 = coef["bias"]
        for name, c in coef.items():
            if name == "bias" or c == 0.0:
                continue
            if name not in features.inputs:
                raise ValueError(f"the calibrated prior mean needs input {name!r}; [model].inputs are {list(features.inputs)}")
            j = features.inputs.index(name)
            b[j] = c * features.scales[j]
            b0 += c * features.centers[j]
        b0 = (b0 - features.target_center) / features.target_scale
        b = b / features.target_scale
    return float(b0), b


class LawMean(FixedMean):
    """m_v(z) = b₀ + bᵀz, a car's calibrated law (or 0 for ``law`` None) in ``features``' standardised units."""

    def __init__(self, features: FeatureSpec, law: VehicleClass | None, step_length: float):
        self.features = features
        self.law = law
        self.step_length = float(step_length)
        self.b0, self.b = standardized_law(features, law, self.step_length)

    def __call__(self, z: np.ndarray) -> np.ndarray:
        """m_v(z), standardised target units, for standardised inputs z (n, dim)."""
        return self.b0 + np.atleast_2d(z) @ self.b

    def torch(self, z: torch.Tensor) -> torch.Tensor:
        """m_v(z) on torch tensors (the training loss)."""
        return self.b0 + z @ torch.as_tensor(self.b, dtype=z.dtype)

    def with_law(self, law: VehicleClass | None) -> "LawMean":
        """The same coordinates with another car's law."""
        return LawMean(self.features, law, self.step_length)

    def to_payload(self) -> dict:
        """The model file's ``law`` (class and vehicle, or None) and ``step_length``."""
        law = None if self.law is None else {"class": self.law.as_dict(), "vehicle": self.law.name}
        return {"law": law, "step_length": self.step_length}

    @classmethod
    def from_payload(cls, features: FeatureSpec, payload: dict) -> "LawMean":
        law, vc = payload.get("law"), None
        if law is not None:
            vc = PhysicsDriverModel.from_payload({**law, "features": payload["features"], "residual_std": 0.0,
                                                  "step_length": payload["step_length"]}).vehicle_class
        return cls(features, vc, float(payload["step_length"]))
