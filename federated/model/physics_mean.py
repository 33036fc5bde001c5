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
- the predictive variance (``residual_variance``, :meth:`PhysicsMeanGP.predict_dist`):
  ``"scaled"`` c_r²·var r(z) + σ_u² (the variance of the scaled model law + c_r·r), or
  ``"epistemic"`` var r(z) + σ_u², the residual GP's full latent variance whatever c_r:
  shrinking the residual's mean toward the law does not remove the uncertainty about the
  residual (with r ~ N(r̄, var r) and the prediction law + c_r·r̄ the error variance is
  (1 − c_r)²·r̄² + var r + noise; σ_u² already holds the (1 − c_r)·r̄ part on the
  conditioning set). The two differ away from the conditioning set, where var r → σ_o².

Because m_v is fixed, a GP with prior mean m_v on t is the same model as a GP with prior
mean 0 (or linear) on t − m_v(z): :mod:`federated.model.gp` is used unchanged (its
parameters, loss, capped conditioning set and predictor). With no law (``law`` None) the
model is the plain GP. File:
``{"format", "kind": "gp_physics", "spec", "features", "state_dict", "law": {"class",
"vehicle", "step_length"}, "residual_scale"}`` (+ ``"residual_variance"`` when not "scaled"; plain values and float64 tensors, read
with ``weights_only=True``).
"""
from __future__ import annotations

import copy

import numpy as np
import torch

from sim.config import VehicleClass

from federated.model.features import FeatureSpec, inputs_from_state
from federated.model.gp import (DTYPE, GPPredictor, GPSpec, conditioning_indices, initial_params, param_bounds,
                                scaled_nll, train_box)
from federated.model.params import as_record
from federated.model.physics_model import PhysicsDriverModel, law_coefficients

FORMAT = "drivefed-model/2"
RESIDUAL_VARIANCES = ("scaled", "epistemic")  # the predictive variance (module docstring)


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
    """GP on the residual of a fixed calibrated law; the driver-model interface of ``GPDriverModel``."""

    kind = "gp_physics"

    def __init__(self, spec: GPSpec, features: FeatureSpec, law: VehicleClass | None, step_length: float,
                 residual_scale: float = 1.0, params: dict[str, np.ndarray] | None = None,
                 residual_variance: str = "scaled"):
        if not features.dynamic:
            raise ValueError("the calibrated prior mean needs the dynamic preset")
        if spec.input_dim != features.dim:
            raise ValueError(f"GP input_dim {spec.input_dim} != number of features {features.dim}")
        self.spec = spec
        self.features = features
        self.law = law
        self.step_length = float(step_length)
        self.residual_scale = float(residual_scale)
        if residual_variance not in RESIDUAL_VARIANCES:
            raise ValueError(f"residual_variance must be one of {RESIDUAL_VARIANCES}, got {residual_variance!r}")
        self.residual_variance = residual_variance
        self.b0, self.b = standardized_law(features, law, self.step_length)
        self._params = {k: np.array(v, dtype=np.float64) for k, v in (params or initial_params(spec)).items()}
        self.cond_z: np.ndarray | None = None
        self.cond_r: np.ndarray | None = None  # residuals t − m_v(z) of the conditioning set
        self._predictor: GPPredictor | None = None

    # -- the residual GP's record (what the federation trains, sends, averages) --------------
    def get_shared(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._params.items()}

    def set_shared(self, params: dict[str, np.ndarray]) -> None:
        self._params = as_record(params, initial_params(self.spec))
        self._predictor = None

    def param_bounds(self):
        return param_bounds(self.spec)

    def train_box(self):
        return train_box(self.spec)

    def law_mean(self, z: np.ndarray) -> np.ndarray:
        """m_v(z) (standardised target units)."""
        return self.b0 + np.atleast_2d(z) @ self.b

    def nll_targets(self, z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The residual t − m_v(z) the GP's scaled NLL reads (the batched trainer's protocol)."""
        return t - (self.b0 + z @ torch.as_tensor(self.b, dtype=z.dtype))

    def loss(self, params: dict[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Scaled NLL of the residual t − m_v(z)."""
        return scaled_nll(params, z, self.nll_targets(z, t))

    def condition(self, z: np.ndarray, t: np.ndarray) -> None:
        """Condition the residual GP on (a capped, evenly spaced subset of) (z, t − m_v(z))."""
        self.condition_residual(z, np.asarray(t, dtype=np.float64) - self.law_mean(z))

    def condition_residual(self, z: np.ndarray, r: np.ndarray) -> None:
        """Condition on given residuals (pooled: each car's data minus its own law)."""
        idx = conditioning_indices(len(r), self.spec.cond_cap)
        self.cond_z = np.array(np.asarray(z, dtype=np.float64)[idx], copy=True)
        self.cond_r = np.array(np.asarray(r, dtype=np.float64)[idx], copy=True)
        self._predictor = None

    def with_law(self, law: VehicleClass | None, residual_scale: float | None = None) -> "PhysicsMeanGP":
        """A copy with another car's law (same GP record and conditioning set)."""
        out = copy.deepcopy(self)
        out.law = law
        out.b0, out.b = standardized_law(self.features, law, self.step_length)
        if residual_scale is not None:
            out.residual_scale = float(residual_scale)
        return out

    def with_residual_variance(self, mode: str) -> "PhysicsMeanGP":
        """A copy whose :meth:`predict_dist` uses the variance ``mode`` (:data:`RESIDUAL_VARIANCES`)."""
        if mode not in RESIDUAL_VARIANCES:
            raise ValueError(f"residual_variance must be one of {RESIDUAL_VARIANCES}, got {mode!r}")
        out = copy.deepcopy(self)
        out.residual_variance = mode
        return out

    # -- prediction ------------------------------------------------------------------------
    def residual_standardized(self, z: np.ndarray) -> np.ndarray:
        """r̄(z), the residual GP's posterior mean (standardised)."""
        if self.cond_z is None:
            raise RuntimeError("model has no conditioning data: call condition(z, t) first")
        if self._predictor is None:
            self._predictor = GPPredictor(self._params, self.cond_z, self.cond_r)
        return self._predictor(z)

    def predict_standardized(self, z: np.ndarray) -> np.ndarray:
        return self.law_mean(z) + self.residual_scale * self.residual_standardized(z)

    def unexplained_var(self) -> float:
        """σ_u² = max(σ_ε², s_c²) (standardised units²): the noise term of :meth:`predict_dist`.

        s_c² = (1/M) Σ_j (r_j − c_r·r̄(z_j))² over the conditioning set (z_j, r_j): the mean
        squared residual the scaled model leaves on training data. With c_r < 1 the part
        (1 − c_r)·r̄ the model does not add stays in it; c_r = 0 gives the law's own training
        residual (the ``calibrated`` baseline's variance), c_r = 1 the GP's noise σ_ε²
        (s_c² ≤ σ_ε² in-sample as a rule).
        """
        if self._predictor is None:
            self.residual_standardized(self.cond_z[:1])  # builds the predictor
        cached = getattr(self, "_unexplained", None)  # (c_r, predictor, σ_u²): stale once either changes
        if cached is None or cached[0] != self.residual_scale or cached[1] is not self._predictor:
            left = self.cond_r - self.residual_scale * self._predictor(self.cond_z)
            cached = (self.residual_scale, self._predictor, max(self._predictor.noise_var, float(np.mean(left ** 2))))
            self._unexplained = cached
        return cached[2]

    def predict_dist(self, x_raw: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Predictive (mean m/s², variance (m/s²)²) for raw inputs ``(n, dim)``.

        mean = m_v(z) + c_r·r̄(z);  variance = v(z) + σ_u² (:meth:`unexplained_var`) with
        ``noise``, v(z) without: v = c_r²·var r(z) (``residual_variance = "scaled"``, the scaled
        residual GP's latent variance) or var r(z) (``"epistemic"``, the residual GP's full
        latent variance, whatever c_r). c_r = 0: the mean is the law alone (no GP term), and
        "scaled" needs no GP at all (O(d) a point). In two halves (:meth:`dist_inputs`,
        :meth:`dist_from_gp`) so that several models can share one batched GP evaluation
        (:class:`federated.model.lockstep.Lockstep`).
        """
        z, gp = self.dist_inputs(x_raw)
        return self.dist_from_gp(z, None if gp is None else gp.mean_and_variance(z, noise=False), noise)

    def dist_inputs(self, x_raw: np.ndarray) -> tuple[np.ndarray, GPPredictor | None]:
        """(z, the residual GP's predictor) that :meth:`predict_dist` evaluates: z standardised (n, dim);
        the predictor None when the law alone is the predictive (c_r = 0, ``"scaled"``)."""
        z = self.features.standardize_x(np.atleast_2d(x_raw))
        if self.residual_scale == 0.0 and self.residual_variance == "scaled":
            return z, None
        if self._predictor is None:
            self.residual_standardized(z[:1])  # builds the predictor
        return z, self._predictor

    def dist_from_gp(self, z: np.ndarray, gp: tuple[np.ndarray, np.ndarray] | None,
                     noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict_dist` from ``gp`` = the residual GP's (posterior mean, latent variance) at z
        (``mean_and_variance(z, noise=False)``; None with no GP, see :meth:`dist_inputs`)."""
        c = self.residual_scale
        if gp is None:  # the law alone, exact and O(d) a point
            mean, var = self.law_mean(z), np.zeros(z.shape[0])
        else:
            r_mean, r_var = gp
            mean = self.law_mean(z) if c == 0.0 else self.law_mean(z) + c * r_mean
            var = r_var if self.residual_variance == "epistemic" else c * c * r_var
        var = var + (self.unexplained_var() if noise else 0.0)
        return self.features.unstandardize_y(mean), var * self.features.target_scale ** 2

    def predict(self, x_raw: np.ndarray) -> np.ndarray:
        """Acceleration (m/s²) for raw inputs ``(n, dim)``: law + c_r·residual."""
        z = self.features.standardize_x(np.atleast_2d(x_raw))
        return self.features.unstandardize_y(self.predict_standardized(z))

    def accel_command(self, **state: np.ndarray) -> np.ndarray:
        """Acceleration (m/s²) over the next step from follower-state arrays (``accel`` = ā, the last applied)."""
        return self.predict(inputs_from_state(self.features, **state))

    # -- files -----------------------------------------------------------------------------
    def to_payload(self) -> dict:
        state = {k: torch.as_tensor(v, dtype=DTYPE) for k, v in self._params.items()}
        if self.cond_z is not None:
            state["cond_z"] = torch.as_tensor(self.cond_z, dtype=DTYPE)
            state["cond_r"] = torch.as_tensor(self.cond_r, dtype=DTYPE)
        law = None
        if self.law is not None:
            law = {"class": self.law.as_dict(), "vehicle": self.law.name}
        return {"format": FORMAT, "kind": self.kind,
                "spec": {"input_dim": self.spec.input_dim, "mean": self.spec.mean, "cond_cap": self.spec.cond_cap},
                "features": self.features.to_dict(), "state_dict": state, "law": law,
                "step_length": self.step_length, "residual_scale": self.residual_scale,
                **({} if self.residual_variance == "scaled" else {"residual_variance": self.residual_variance})}

    @classmethod
    def from_payload(cls, payload: dict) -> "PhysicsMeanGP":
        spec = GPSpec(**payload["spec"])
        features = FeatureSpec.from_dict(payload["features"])
        law = payload.get("law")
        vc = None
        if law is not None:
            vc = PhysicsDriverModel.from_payload({**law, "features": payload["features"], "residual_std": 0.0,
                                                  "step_length": payload["step_length"]}).vehicle_class
        state = dict(payload["state_dict"])
        cond_z, cond_r = state.pop("cond_z", None), state.pop("cond_r", None)
        model = cls(spec, features, vc, float(payload["step_length"]), float(payload["residual_scale"]),
                    {k: v.numpy() for k, v in state.items()}, payload.get("residual_variance", "scaled"))
        if cond_z is not None:
            model.cond_z, model.cond_r = cond_z.numpy().copy(), cond_r.numpy().copy()
        return model
