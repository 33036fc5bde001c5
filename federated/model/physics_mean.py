"""A GP driver model whose prior mean is the car's calibrated Eq. 1-2 law (the third mean kind).

In standardised coordinates (:mod:`federated.model.features`) with the dynamic target
t = (y − 0)/1, y the next-step acceleration (m/s²):

    t = m_v(z) + r(z),   r ~ GP(m_r, c),   prediction  t̂(z) = m_v(z) + c_r·r̄(z)

- m_v(z): the car's own calibrated law (:func:`federated.model.physics_model.law_coefficients`),
  affine in z, **fixed and never shared** (each car its own calibration);
- r: the residual acceleration, a GP with zero mean (``residual_mean = "zero"``) or the
  linear mean w₀ + wᵀz (``"linear"``, the ``_mean`` family), trained by the usual scaled NLL
  on r = t − m_v(z) (:mod:`federated.model.gp`); what the federation trains, sends and
  averages is exactly that GP's record: log σ_o, log l, log σ_ε (+ mean_weights);
- c_r (``residual_scale``, −): the residual is scaled before it is added; c_r = 1 is the
  posterior mean, c_r = 0 the law alone. Fed back in a rollout the full residual (c_r = 1)
  can destabilise the lag loop, so c_r is chosen on training data by rollouts
  (:mod:`federated.model.residual_scale`).

Because m_v is fixed, a GP with prior mean m_v on t is the same model as a GP with prior
mean 0 (or linear) on t − m_v(z): :mod:`federated.model.gp` is used unchanged. File:
``{"format", "kind": "gp_physics", "spec", "features", "state_dict", "law": {"class",
"vehicle", "step_length"}, "residual_scale"}`` (plain values and float64 tensors, read
with ``weights_only=True``).
"""
from __future__ import annotations

import copy

import numpy as np
import torch

from sim.config import VehicleClass

from federated.model.driver_model import GPDriverModel
from federated.model.features import FeatureSpec, inputs_from_state
from federated.model.gp import GPSpec
from federated.model.physics_model import PhysicsDriverModel, law_coefficients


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


class PhysicsMeanGP:
    """GP on the residual of a fixed calibrated law; the driver-model interface of GPDriverModel."""

    kind = "gp_physics"

    def __init__(self, spec: GPSpec, features: FeatureSpec, law: VehicleClass | None, step_length: float,
                 residual_scale: float = 1.0, params: dict[str, np.ndarray] | None = None):
        if not features.dynamic:
            raise ValueError("the calibrated prior mean needs the dynamic preset")
        self.gp = GPDriverModel(spec, features, params)
        self.features = features
        self.spec = spec
        self.law = law
        self.step_length = float(step_length)
        self.residual_scale = float(residual_scale)
        self.b0, self.b = standardized_law(features, law, self.step_length)

    # -- the GP's interface, on the residual ---------------------------------------------
    def get_shared(self) -> dict[str, np.ndarray]:
        return self.gp.get_shared()

    def set_shared(self, params: dict[str, np.ndarray]) -> None:
        self.gp.set_shared(params)

    def param_bounds(self):
        return self.gp.param_bounds()

    def train_box(self):
        return self.gp.train_box()

    def law_mean(self, z: np.ndarray) -> np.ndarray:
        """m_v(z) (standardised target units)."""
        return self.b0 + np.atleast_2d(z) @ self.b

    def loss(self, params: dict[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Scaled NLL of the residual t − m_v(z)."""
        m = self.b0 + z @ torch.as_tensor(self.b, dtype=z.dtype)
        return self.gp.loss(params, z, t - m)

    def condition(self, z: np.ndarray, t: np.ndarray) -> None:
        """Condition the residual GP on (z, t − m_v(z))."""
        self.gp.condition(z, np.asarray(t, dtype=np.float64) - self.law_mean(z))

    def condition_residual(self, z: np.ndarray, r: np.ndarray) -> None:
        """Condition on given residuals (pooled: each car's data minus its own law)."""
        self.gp.condition(z, r)

    def with_law(self, law: VehicleClass | None, residual_scale: float | None = None) -> "PhysicsMeanGP":
        """A copy with another car's law (same GP record and conditioning set)."""
        out = copy.deepcopy(self)
        out.law = law
        out.b0, out.b = standardized_law(self.features, law, self.step_length)
        if residual_scale is not None:
            out.residual_scale = float(residual_scale)
        return out

    # -- prediction ------------------------------------------------------------------------
    def residual_standardized(self, z: np.ndarray) -> np.ndarray:
        """r̄(z), the residual GP's posterior mean (standardised)."""
        return self.gp.predict_standardized(z)

    def predict_standardized(self, z: np.ndarray) -> np.ndarray:
        return self.law_mean(z) + self.residual_scale * self.residual_standardized(z)

    def predict(self, x_raw: np.ndarray) -> np.ndarray:
        """Acceleration (m/s²) for raw inputs ``(n, dim)``: law + c_r·residual."""
        z = self.features.standardize_x(np.atleast_2d(x_raw))
        return self.features.unstandardize_y(self.predict_standardized(z))

    def accel_command(self, **state: np.ndarray) -> np.ndarray:
        return self.predict(inputs_from_state(self.features, **state))

    # -- files -----------------------------------------------------------------------------
    def to_payload(self) -> dict:
        payload = self.gp.to_payload()
        law = None if self.law is None else PhysicsDriverModel(self.law, self.step_length).to_payload()
        payload.update(kind=self.kind, residual_scale=self.residual_scale, step_length=self.step_length,
                       law=None if law is None else {"class": law["class"], "vehicle": law["vehicle"]})
        return payload

    @classmethod
    def from_payload(cls, payload: dict) -> "PhysicsMeanGP":
        gp = GPDriverModel.from_payload({**payload, "kind": "gp"})
        law = payload.get("law")
        vc = None
        if law is not None:
            vc = PhysicsDriverModel.from_payload({**law, "features": payload["features"], "residual_std": 0.0,
                                                  "step_length": payload["step_length"]}).vehicle_class
        model = cls(gp.spec, gp.features, vc, float(payload["step_length"]), float(payload["residual_scale"]))
        model.gp = gp
        return model
