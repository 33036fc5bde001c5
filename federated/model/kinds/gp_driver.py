"""The one GP driver model: the paper's GP (:mod:`federated.model.gp.gaussian_process`), its prior mean an object.

In standardised coordinates (:mod:`federated.model.features`) the model is

    t = m(z) + r(z),   r ~ GP(m_r, c),   prediction  t̂(z) = m(z) + c_r·r̄(z)

- m_r, the GP's own prior mean, is part of the shared record (``GPSpec.mean``): ``"zero"``
  or the linear w₀ + wᵀz (``"linear"``, the ``_mean`` family); the federation trains, sends
  and averages the GP's record only: log σ_o, log l, log σ_ε (+ mean_weights).
- m, the fixed prior mean, is an object or nothing:
  - ``law_prior=None``: the paper's GP (kind ``"gp"``); t̂ = r̄, noise σ_ε².
  - a :class:`~federated.model.kinds.physics_mean.LawMean`: a car's calibrated Eq. 1-2 law, affine in
    z, fixed and never shared (kind ``"gp_physics"``; the law may be ``None``, m = 0, for the
    plain GP of a recorded experiment). The GP is trained and conditioned on the residual
    t − m(z). c_r (``residual_scale``) scales the residual (c_r = 0: the law alone), chosen
    on training data by rollouts (:mod:`federated.model.selection.residual_scale`); the noise term is
    σ_u² (:meth:`GPDriverModel.unexplained_var`), and the predictive variance is c_r²·var r(z)
    + σ_u² (``residual_variance = "scaled"``) or var r(z) + σ_u² (``"epistemic"``, the residual
    GP's full latent variance whatever c_r: shrinking the residual's mean toward the law does
    not remove the uncertainty about it; with r ~ N(r̄, var r) the error variance of law +
    c_r·r̄ is (1 − c_r)²·r̄² + var r + noise, and σ_u² holds the (1 − c_r)·r̄ part on the
    conditioning set).

Because m is fixed, a GP with prior mean m on t is the same model as a GP with prior mean m_r
on t − m(z): the GP's parameters, loss, capped conditioning set and predictor are used
unchanged. Files (:func:`federated.model.driver_model.save_model`): ``{"kind", "spec",
"features", "state_dict"}`` with the parameters and ``cond_z``/``cond_t`` (``cond_r`` under a
law) as float64 tensors; under a law also ``"law": {"class", "vehicle"}`` (or None),
``"step_length"``, ``"residual_scale"`` (+ ``"residual_variance"`` when not "scaled").
"""
from __future__ import annotations

import copy

import numpy as np
import torch

from sim.config.experiment import VehicleClass

from federated.model.features import FeatureSpec, inputs_from_state
from federated.model.gp.gaussian_process import DTYPE, GPPredictor, GPSpec, conditioning_indices, initial_params, param_bounds, scaled_nll, train_box
from federated.model.params import as_record
from federated.model.kinds.physics_mean import RESIDUAL_VARIANCES, LawMean


class GPDriverModel:
    """A GP driver model with prior mean ``law_prior`` (None: the paper's GP; see the module docstring)."""

    def __init__(self, spec: GPSpec, features: FeatureSpec, params: dict[str, np.ndarray] | None = None, *,
                 law_prior: LawMean | None = None, residual_scale: float = 1.0, residual_variance: str = "scaled"):
        if spec.input_dim != features.dim:
            raise ValueError(f"GP input_dim {spec.input_dim} != number of features {features.dim}")
        if law_prior is not None and not features.dynamic:
            raise ValueError("the calibrated prior mean needs the dynamic preset")
        if residual_variance not in RESIDUAL_VARIANCES:
            raise ValueError(f"residual_variance must be one of {RESIDUAL_VARIANCES}, got {residual_variance!r}")
        if law_prior is None and (residual_scale != 1.0 or residual_variance != "scaled"):
            raise ValueError("residual_scale and residual_variance need a law prior mean")
        self.spec = spec
        self.features = features
        self.law_prior = law_prior
        self.residual_scale = float(residual_scale)
        self.residual_variance = residual_variance
        self._params = {k: np.array(v, dtype=np.float64) for k, v in (params or initial_params(spec)).items()}
        self.cond_z: np.ndarray | None = None
        self.cond_t: np.ndarray | None = None  # the GP's conditioning targets: t, or t − m(z) under a law
        self._predictor: GPPredictor | None = None
        self.about: dict = {}  # what the file it was loaded from belongs to (driver_model.ABOUT_KEYS)

    @property
    def kind(self) -> str:
        return "gp" if self.law_prior is None else "gp_physics"

    @property
    def law(self) -> VehicleClass | None:
        """The car's calibrated law of the prior mean (None: none, or no law prior at all)."""
        return None if self.law_prior is None else self.law_prior.law

    # -- shared parameters -------------------------------------------------------------
    def get_shared(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._params.items()}

    def set_shared(self, params: dict[str, np.ndarray]) -> None:
        self._params = as_record(params, initial_params(self.spec))
        self._predictor = None

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return param_bounds(self.spec)

    def train_box(self) -> dict[str, tuple[float, float]]:
        return train_box(self.spec)

    def law_mean(self, z: np.ndarray) -> np.ndarray:
        """m(z) (standardised target units): the law prior's, zeros without one."""
        z = np.atleast_2d(z)
        return np.zeros(z.shape[0]) if self.law_prior is None else self.law_prior(z)

    def nll_targets(self, z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The targets the GP's scaled NLL reads: t, or the residual t − m(z) (the batched trainer's protocol)."""
        return t if self.law_prior is None else t - self.law_prior.torch(z)

    def loss(self, params: dict[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The scaled NLL of :meth:`nll_targets`."""
        return scaled_nll(params, z, self.nll_targets(z, t))

    # -- conditioning ----------------------------------------------------------------------
    def condition(self, z: np.ndarray, t: np.ndarray) -> None:
        """Condition predictions on (a capped, evenly spaced subset of) standardised data (z, t)."""
        t = np.asarray(t, dtype=np.float64)
        self.condition_residual(z, t if self.law_prior is None else t - self.law_prior(z))

    def condition_residual(self, z: np.ndarray, r: np.ndarray) -> None:
        """Condition on given GP targets (pooled: each car's data minus its own law)."""
        idx = conditioning_indices(len(r), self.spec.cond_cap)
        self.cond_z = np.array(np.asarray(z, dtype=np.float64)[idx], copy=True)
        self.cond_t = np.array(np.asarray(r, dtype=np.float64)[idx], copy=True)
        self._predictor = None

    def with_law(self, law: VehicleClass | None, residual_scale: float | None = None) -> "GPDriverModel":
        """A copy with another car's law (same GP record and conditioning set); needs a law prior."""
        if self.law_prior is None:
            raise ValueError("with_law needs a model with a law prior mean")
        out = copy.deepcopy(self)
        out.law_prior = self.law_prior.with_law(law)
        if residual_scale is not None:
            out.residual_scale = float(residual_scale)
        return out

    def with_residual_variance(self, mode: str) -> "GPDriverModel":
        """A copy whose :meth:`predict_dist` uses the variance ``mode`` (``RESIDUAL_VARIANCES``)."""
        if mode not in RESIDUAL_VARIANCES:
            raise ValueError(f"residual_variance must be one of {RESIDUAL_VARIANCES}, got {mode!r}")
        if self.law_prior is None:
            raise ValueError("with_residual_variance needs a model with a law prior mean")
        out = copy.deepcopy(self)
        out.residual_variance = mode
        return out

    # -- prediction ------------------------------------------------------------------------
    def predictor(self) -> GPPredictor:
        """The GP's posterior on the conditioning set (built once per parameters and data)."""
        if self.cond_z is None or self.cond_t is None:
            raise RuntimeError("model has no conditioning data: call condition(z, t) first")
        if self._predictor is None:
            self._predictor = GPPredictor(self._params, self.cond_z, self.cond_t)
        return self._predictor

    def residual_standardized(self, z: np.ndarray) -> np.ndarray:
        """r̄(z), the GP's posterior mean (standardised)."""
        return self.predictor()(z)

    def predict_standardized(self, z: np.ndarray) -> np.ndarray:
        """t̂(z) = m(z) + c_r·r̄(z) (r̄(z) alone without a law prior)."""
        return self.mean_from_gp(z, self.predictor()(z))

    def mean_from_gp(self, z: np.ndarray, r: np.ndarray) -> np.ndarray:
        """:meth:`predict_standardized` from ``r`` = the predictor's posterior mean at z (the half
        several models share in one batched evaluation, :meth:`federated.model.gp.lockstep.Lockstep.predict`)."""
        if self.law_prior is None:
            return r
        return self.law_prior(z) + self.residual_scale * r

    def predict(self, x_raw: np.ndarray) -> np.ndarray:
        """Posterior mean in physical units for raw inputs ``(n, dim)``."""
        z = self.features.standardize_x(self.features.raw_inputs(x_raw))
        return self.features.unstandardize_y(self.predict_standardized(z))

    def unexplained_var(self) -> float:
        """The noise term of :meth:`predict_dist` (standardised units²).

        Without a law prior σ_ε² (+ jitter). Under one σ_u² = max(σ_ε², s_c²) with s_c² =
        (1/M) Σ_j (r_j − c_r·r̄(z_j))² over the conditioning set (z_j, r_j): the mean squared
        residual the scaled model leaves on training data. With c_r < 1 the part (1 − c_r)·r̄
        the model does not add stays in it; c_r = 0 gives the law's own training residual (the
        ``calibrated`` baseline's variance), c_r = 1 the GP's noise σ_ε² (s_c² ≤ σ_ε² in-sample
        as a rule).
        """
        gp = self.predictor()
        if self.law_prior is None:
            return gp.noise_var
        cached = getattr(self, "_unexplained", None)  # (c_r, predictor, σ_u²): stale once either changes
        if cached is None or cached[0] != self.residual_scale or cached[1] is not gp:
            left = self.cond_t - self.residual_scale * gp(self.cond_z)
            cached = (self.residual_scale, gp, max(gp.noise_var, float(np.mean(left ** 2))))
            self._unexplained = cached
        return cached[2]

    def predict_dist(self, x_raw: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Predictive (mean, variance) in physical units (variance in units², of y with ``noise``, else latent).

        mean = m(z) + c_r·r̄(z); variance = v(z) + :meth:`unexplained_var` with ``noise``, v(z)
        without: v = c_r²·var r(z) (``"scaled"``; var r(z) alone without a law prior) or
        var r(z) (``"epistemic"``). c_r = 0: the mean is the law alone, and "scaled" needs no GP
        at all (O(d) a point). In two halves (:meth:`dist_inputs`, :meth:`dist_from_gp`) so that
        several models can share one batched GP evaluation (:class:`federated.model.gp.lockstep.Lockstep`).
        """
        z, gp = self.dist_inputs(x_raw)
        return self.dist_from_gp(z, None if gp is None else gp.mean_and_variance(z, noise=False), noise)

    def dist_inputs(self, x_raw: np.ndarray) -> tuple[np.ndarray, GPPredictor | None]:
        """(z standardised (n, dim), the GP predictor :meth:`predict_dist` evaluates); the predictor is
        None when the law alone is the predictive (c_r = 0, ``"scaled"``)."""
        z = self.features.standardize_x(self.features.raw_inputs(x_raw))
        if self.law_prior is not None and self.residual_scale == 0.0 and self.residual_variance == "scaled":
            return z, None
        return z, self.predictor()

    def dist_from_gp(self, z: np.ndarray, gp: tuple[np.ndarray, np.ndarray] | None,
                     noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict_dist` from ``gp`` = the predictor's (posterior mean, latent variance) at z
        (``mean_and_variance(z, noise=False)``; None with no GP, see :meth:`dist_inputs`)."""
        if self.law_prior is None:
            mean, latent = gp
            var = latent + self.unexplained_var() if noise else latent
        else:
            if gp is None:  # the law alone, exact and O(d) a point
                mean, var = self.law_prior(z), np.zeros(z.shape[0])
            else:
                c = self.residual_scale
                r_mean, r_var = gp
                mean = self.law_prior(z) if c == 0.0 else self.law_prior(z) + c * r_mean
                var = r_var if self.residual_variance == "epistemic" else c * c * r_var
            var = var + (self.unexplained_var() if noise else 0.0)
        return self.features.unstandardize_y(mean), var * self.features.target_scale ** 2

    def accel_command(self, **state: np.ndarray) -> np.ndarray:
        """Acceleration (m/s²) over the next step from follower-state arrays (dynamic presets;
        ``accel`` = ā, the last applied)."""
        if not self.features.dynamic:
            raise ValueError(f"preset {self.features.preset!r} does not predict acceleration")
        return self.predict(inputs_from_state(self.features, **state))

    # -- files -----------------------------------------------------------------------------
    def to_payload(self) -> dict:
        """The file's content but ``format`` and ``about`` (:func:`~federated.model.driver_model.save_model` adds them)."""
        state = {k: torch.as_tensor(v, dtype=DTYPE) for k, v in self._params.items()}
        target = "cond_t" if self.law_prior is None else "cond_r"
        if self.cond_z is not None and self.cond_t is not None:
            state["cond_z"] = torch.as_tensor(self.cond_z, dtype=DTYPE)
            state[target] = torch.as_tensor(self.cond_t, dtype=DTYPE)
        payload = {"kind": self.kind,
                   "spec": {"input_dim": self.spec.input_dim, "mean": self.spec.mean, "cond_cap": self.spec.cond_cap},
                   "features": self.features.to_dict(), "state_dict": state}
        if self.law_prior is not None:
            payload.update(self.law_prior.to_payload(), residual_scale=self.residual_scale)
            if self.residual_variance != "scaled":
                payload["residual_variance"] = self.residual_variance
        return payload

    @classmethod
    def from_payload(cls, payload: dict) -> "GPDriverModel":
        spec = GPSpec(**payload["spec"])
        features = FeatureSpec.from_dict(payload["features"])
        state = dict(payload["state_dict"])
        law_prior, options, target = None, {}, "cond_t"
        if payload["kind"] == "gp_physics":
            law_prior, target = LawMean.from_payload(features, payload), "cond_r"
            options = {"residual_scale": float(payload["residual_scale"]),
                       "residual_variance": payload.get("residual_variance", "scaled")}
        cond_z, cond_t = state.pop("cond_z", None), state.pop(target, None)
        model = cls(spec, features, law_prior=law_prior, **options)
        model.set_shared({k: v.numpy() for k, v in state.items()})
        if cond_z is not None and cond_t is not None:
            model.cond_z, model.cond_t = cond_z.numpy().copy(), cond_t.numpy().copy()
        return model
