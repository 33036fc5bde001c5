"""The one GP driver model: the paper's GP (:mod:`federated.model.gp.gaussian_process`) of a mean, a kernel and a fixed mean.

In standardised coordinates (:mod:`federated.model.features`) the model is

    t = m(z) + r(z),   r ~ GP(m_r, c),   prediction  t̂(z) = m(z) + c_r·r̄(z)

with three parts, each an object (:mod:`federated.model.gp.means`, :mod:`federated.model.gp.kernels`):

- ``mean``, m_r, the GP's own mean: :class:`~federated.model.gp.means.ZeroMean` or
  :class:`~federated.model.gp.means.LinearMean` (the ``_mean`` family), named in a file by
  ``GPSpec.mean``; ``kernel``, c: :class:`~federated.model.gp.kernels.RBF`. The federation
  trains, sends and averages their record only: log σ_o, log l, log σ_ε (+ mean_weights).
- ``law_prior``, m, the fixed mean (:class:`~federated.model.gp.means.FixedMean`, kept as
  ``prior``), never shared:
  - None (:data:`~federated.model.gp.means.NO_FIXED_MEAN`): the paper's GP (kind ``"gp"``);
    t̂ = r̄, noise σ_ε².
  - a :class:`~federated.model.kinds.physics_mean.LawMean`: a car's calibrated Eq. 1-2 law, affine in
    z (kind ``"gp_physics"``; the law may be ``None``, m = 0, for the plain GP of a recorded
    experiment). The GP is trained and conditioned on the residual t − m(z). c_r
    (``residual_scale``) scales the residual (c_r = 0: the law alone), chosen on training data
    by rollouts (:mod:`federated.model.selection.residual_scale`); the noise term is σ_u²
    (:meth:`GPDriverModel.unexplained_var`), and the predictive variance is c_r²·var r(z) + σ_u²
    (``residual_variance = "scaled"``) or var r(z) + σ_u² (``"epistemic"``, the residual GP's
    full latent variance whatever c_r: shrinking the residual's mean toward the law does not
    remove the uncertainty about it; with r ~ N(r̄, var r) the error variance of law + c_r·r̄ is
    (1 − c_r)²·r̄² + var r + noise, and σ_u² holds the (1 − c_r)·r̄ part on the conditioning set).

Because m is fixed, a GP with prior mean m + m_r on t is the same model as a GP with prior mean
m_r on t − m(z): the GP's parameters, loss, capped conditioning set and predictor are used
unchanged; what differs between the kinds is the fixed mean's (its targets, its predictive, its
noise term, its file fields). Files (:func:`federated.model.driver_model.save_model`):
``{"kind", "spec", "features", "state_dict"}`` with the parameters and ``cond_z``/``cond_t``
(``cond_r`` under a law) as float64 tensors; under a law also ``"law": {"class", "vehicle"}``
(or None), ``"step_length"``, ``"residual_scale"`` (+ ``"residual_variance"`` when not "scaled").
A model of another mean or kernel than the file knows trains, federates and predicts, but is not
saved (``to_payload`` raises ValueError).
"""
from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch

from sim.config.experiment import VehicleClass

from federated.model.features import FeatureSpec, inputs_from_state
from federated.model.gp.gaussian_process import DTYPE, GPPredictor, GPSpec, conditioning_indices, initial_params, param_bounds, scaled_nll, train_box
from federated.model.gp.kernels import RBF, Kernel
from federated.model.gp.means import MEANS, NO_FIXED_MEAN, RESIDUAL_VARIANCES, FixedMean, Mean, gp_mean
from federated.model.params import as_record
from federated.model.kinds.physics_mean import LawMean


class GPDriverModel:
    """A GP driver model of a mean, a kernel and a fixed mean ``law_prior`` (None: the paper's GP; see the
    module docstring). ``mean`` None: the one ``spec.mean`` names; ``spec.mean`` is set to ``mean.name``."""

    def __init__(self, spec: GPSpec, features: FeatureSpec, params: dict[str, np.ndarray] | None = None, *,
                 mean: Mean | None = None, kernel: Kernel | None = None, law_prior: FixedMean | None = None,
                 residual_scale: float = 1.0, residual_variance: str = "scaled"):
        if spec.input_dim != features.dim:
            raise ValueError(f"GP input_dim {spec.input_dim} != number of features {features.dim}")
        if residual_variance not in RESIDUAL_VARIANCES:
            raise ValueError(f"residual_variance must be one of {RESIDUAL_VARIANCES}, got {residual_variance!r}")
        self.mean = gp_mean(spec.mean) if mean is None else mean
        self.kernel = RBF() if kernel is None else kernel
        self.prior = NO_FIXED_MEAN if law_prior is None else law_prior
        self.prior.check(features, residual_scale, residual_variance)
        self.spec = spec if spec.mean == self.mean.name else dataclasses.replace(spec, mean=self.mean.name)
        self.features = features
        self.residual_scale = float(residual_scale)
        self.residual_variance = residual_variance
        self._params = {k: np.array(v, dtype=np.float64) for k, v in (params or self._initial()).items()}
        self.cond_z: np.ndarray | None = None
        self.cond_t: np.ndarray | None = None  # the GP's conditioning targets: t, or t − m(z) under a law
        self._predictor: GPPredictor | None = None
        self._unexplained: tuple | None = None  # (c_r, predictor, σ_u²) of unexplained_var
        self.about: dict = {}  # what the file it was loaded from belongs to (driver_model.ABOUT_KEYS)

    @property
    def kind(self) -> str:
        return self.prior.kind

    @property
    def law(self) -> VehicleClass | None:
        """The car's calibrated law of the prior mean (None: none, or no law prior at all)."""
        return self.prior.law

    # -- shared parameters -------------------------------------------------------------
    def _initial(self) -> dict[str, np.ndarray]:
        return initial_params(self.spec, self.mean, self.kernel)

    def get_shared(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._params.items()}

    def set_shared(self, params: dict[str, np.ndarray]) -> None:
        self._params = as_record(params, self._initial())
        self._predictor = None

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return param_bounds(self.spec, self.mean, self.kernel)

    def train_box(self) -> dict[str, tuple[float, float]]:
        return train_box(self.spec, self.mean, self.kernel)

    def law_mean(self, z: np.ndarray) -> np.ndarray:
        """m(z) (standardised target units): the fixed mean's, zeros without one."""
        return self.prior(np.atleast_2d(z))

    def nll_targets(self, z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The targets the GP's scaled NLL reads: t, or the residual t − m(z) (the batched trainer's protocol)."""
        return self.prior.residual_torch(z, t)

    def loss(self, params: dict[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The scaled NLL of :meth:`nll_targets`."""
        return scaled_nll(params, z, self.nll_targets(z, t), self.mean, self.kernel)

    # -- conditioning ----------------------------------------------------------------------
    def condition(self, z: np.ndarray, t: np.ndarray) -> None:
        """Condition predictions on (a capped, evenly spaced subset of) standardised data (z, t)."""
        self.condition_residual(z, self.prior.residual(z, np.asarray(t, dtype=np.float64)))

    def condition_residual(self, z: np.ndarray, r: np.ndarray) -> None:
        """Condition on given GP targets (pooled: each car's data minus its own law)."""
        idx = conditioning_indices(len(r), self.spec.cond_cap)
        self.cond_z = np.array(np.asarray(z, dtype=np.float64)[idx], copy=True)
        self.cond_t = np.array(np.asarray(r, dtype=np.float64)[idx], copy=True)
        self._predictor = None

    def with_law(self, law: VehicleClass | None, residual_scale: float | None = None) -> "GPDriverModel":
        """A copy with another car's law (same GP record and conditioning set); needs a law prior."""
        prior = self.prior.with_law(law)
        out = copy.deepcopy(self)
        out.prior = prior
        if residual_scale is not None:
            out.residual_scale = float(residual_scale)
        return out

    def with_residual_variance(self, mode: str) -> "GPDriverModel":
        """A copy whose :meth:`predict_dist` uses the variance ``mode`` (``RESIDUAL_VARIANCES``)."""
        if mode not in RESIDUAL_VARIANCES:
            raise ValueError(f"residual_variance must be one of {RESIDUAL_VARIANCES}, got {mode!r}")
        self.prior.check(self.features, self.residual_scale, mode)
        out = copy.deepcopy(self)
        out.residual_variance = mode
        return out

    # -- prediction ------------------------------------------------------------------------
    def predictor(self) -> GPPredictor:
        """The GP's posterior on the conditioning set (built once per parameters and data)."""
        if self.cond_z is None or self.cond_t is None:
            raise RuntimeError("model has no conditioning data: call condition(z, t) first")
        if self._predictor is None:
            self._predictor = GPPredictor(self._params, self.cond_z, self.cond_t, self.mean, self.kernel)
        return self._predictor

    def residual_standardized(self, z: np.ndarray) -> np.ndarray:
        """r̄(z), the GP's posterior mean (standardised)."""
        return self.predictor()(z)

    def predict_standardized(self, z: np.ndarray) -> np.ndarray:
        """t̂(z) = m(z) + c_r·r̄(z) (r̄(z) alone without a fixed mean)."""
        return self.mean_from_gp(z, self.predictor()(z))

    def mean_from_gp(self, z: np.ndarray, r: np.ndarray) -> np.ndarray:
        """:meth:`predict_standardized` from ``r`` = the predictor's posterior mean at z (the half
        several models share in one batched evaluation, :meth:`federated.model.gp.lockstep.Lockstep.predict`)."""
        return self.prior.predictive_mean(z, r, self.residual_scale)

    def predict(self, x_raw: np.ndarray) -> np.ndarray:
        """Posterior mean in physical units for raw inputs ``(n, dim)``."""
        z = self.features.standardize_x(self.features.raw_inputs(x_raw))
        return self.features.unstandardize_y(self.predict_standardized(z))

    def unexplained_var(self) -> float:
        """The noise term of :meth:`predict_dist` (standardised units²): σ_ε² (+ jitter) without a fixed
        mean, σ_u² under one (:meth:`~federated.model.gp.means.FixedMean.unexplained_var`: c_r = 0 gives the
        law's own training residual, the ``calibrated`` baseline's variance)."""
        gp = self.predictor()
        cached = self._unexplained  # stale once c_r or the predictor changes
        if cached is None or cached[0] != self.residual_scale or cached[1] is not gp:
            cached = (self.residual_scale, gp, self.prior.unexplained_var(gp, self.residual_scale, self.cond_z, self.cond_t))
            self._unexplained = cached
        return cached[2]

    def predict_dist(self, x_raw: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Predictive (mean, variance) in physical units (variance in units², of y with ``noise``, else latent).

        mean = m(z) + c_r·r̄(z); variance = v(z) + :meth:`unexplained_var` with ``noise``, v(z)
        without: v = c_r²·var r(z) (``"scaled"``; var r(z) alone without a fixed mean) or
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
        return z, self.predictor() if self.prior.needs_gp(self.residual_scale, self.residual_variance) else None

    def dist_from_gp(self, z: np.ndarray, gp: tuple[np.ndarray, np.ndarray] | None,
                     noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict_dist` from ``gp`` = the predictor's (posterior mean, latent variance) at z
        (``mean_and_variance(z, noise=False)``; None with no GP, see :meth:`dist_inputs`)."""
        mean, var = self.prior.predictive(z, gp, self.residual_scale, self.residual_variance)
        if noise:
            var = var + self.unexplained_var()
        return self.features.unstandardize_y(mean), var * self.features.target_scale ** 2

    def accel_command(self, **state: np.ndarray) -> np.ndarray:
        """Acceleration (m/s²) over the next step from follower-state arrays (dynamic presets;
        ``accel`` = ā, the last applied)."""
        if not self.features.dynamic:
            raise ValueError(f"preset {self.features.preset!r} does not predict acceleration")
        return self.predict(inputs_from_state(self.features, **state))

    # -- files -----------------------------------------------------------------------------
    def to_payload(self) -> dict:
        """The file's content but ``format`` and ``about`` (:func:`~federated.model.driver_model.save_model` adds them);
        ValueError for a mean or kernel a file cannot name."""
        if MEANS.get(self.mean.name) is not type(self.mean) or not self.kernel.in_file:
            raise ValueError(f"a model file holds the {' or '.join(MEANS)} mean and the RBF kernel, "
                             f"not {type(self.mean).__name__} and {type(self.kernel).__name__}")
        state = {k: torch.as_tensor(v, dtype=DTYPE) for k, v in self._params.items()}
        if self.cond_z is not None and self.cond_t is not None:
            state["cond_z"] = torch.as_tensor(self.cond_z, dtype=DTYPE)
            state[self.prior.targets] = torch.as_tensor(self.cond_t, dtype=DTYPE)
        payload = {"kind": self.kind,
                   "spec": {"input_dim": self.spec.input_dim, "mean": self.spec.mean, "cond_cap": self.spec.cond_cap},
                   "features": self.features.to_dict(), "state_dict": state}
        payload.update(self.prior.payload(self.residual_scale, self.residual_variance))
        return payload

    @classmethod
    def from_payload(cls, payload: dict) -> "GPDriverModel":
        spec = GPSpec(**payload["spec"])
        features = FeatureSpec.from_dict(payload["features"])
        state = dict(payload["state_dict"])
        law_prior, options = None, {}
        if payload["kind"] == "gp_physics":  # the file's kind names its fixed mean
            law_prior = LawMean.from_payload(features, payload)
            options = {"residual_scale": float(payload["residual_scale"]),
                       "residual_variance": payload.get("residual_variance", "scaled")}
        model = cls(spec, features, law_prior=law_prior, **options)
        cond_z, cond_t = state.pop("cond_z", None), state.pop(model.prior.targets, None)
        model.set_shared({k: v.numpy() for k, v in state.items()})
        if cond_z is not None and cond_t is not None:
            model.cond_z, model.cond_t = cond_z.numpy().copy(), cond_t.numpy().copy()
        return model
