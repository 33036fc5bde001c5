"""The GP's prior means as objects (GPyTorch's shape): the GP's own mean and the fixed mean under it.

In standardised coordinates (:mod:`federated.model.features`) a GP driver model is

    t = m(z) + r(z),   r ~ GP(m_r, c),   prediction  t̂(z) = m(z) + c_r·r̄(z)

with two means:

- m_r, the GP's own mean (:class:`Mean`), whose parameters are entries of the shared record
  (trained, sent and averaged with the kernel's): :class:`ZeroMean` (m_r = 0, the paper's) or
  :class:`LinearMean` (m_r = w₀ + wᵀz, ``mean_weights`` (d+1,): a function that transfers between
  vehicles, e.g. the linear ACC law). A model file names it by ``name`` (``GPSpec.mean``), read
  back through :data:`MEANS`.
- m, a fixed mean (:class:`FixedMean`), never shared: the GP is trained and conditioned on the
  residual t − m(z), the prediction is m(z) + c_r·r̄(z), the noise term the in-sample σ_u²
  (:meth:`FixedMean.unexplained_var`), the predictive variance c_r²·var r + σ_u² (``"scaled"``)
  or var r + σ_u² (``"epistemic"``). A car's calibrated law is one
  (:class:`~federated.model.kinds.physics_mean.LawMean`). :data:`NO_FIXED_MEAN` is none: the
  paper's GP, t̂ = r̄, noise σ_ε².

A user's mean is one class: a :class:`Mean` with ``__call__`` and ``torch`` (and its parameters,
if it has any), or a :class:`FixedMean` with ``__call__`` and ``torch``
(tests/test_gp_parts.py: a constant-time-headway law). Optional pieces of a :class:`Mean`, without
which the caller falls back: ``affine`` (the stacked posterior means and the replay's design rows),
``batched_residual`` and ``batched_gradient`` (the closed-form fleet trainer; else autograd).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from federated.model.features import FeatureSpec

WEIGHT_BOUND = 1.0e3  # |w| plausible at all (standardised units)
WEIGHT_BOX = (-100.0, 100.0)  # the box training projects the weights onto
RESIDUAL_VARIANCES = ("scaled", "epistemic")  # the predictive variance under a fixed mean (module docstring)


class Mean(ABC):
    """The GP's own prior mean m_r(z; θ) (standardised target units); θ: its entries of the shared record."""

    name = ""  # the model file's GPSpec.mean (a name in MEANS)

    def initial_params(self, input_dim: int) -> dict[str, np.ndarray]:
        return {}

    def param_bounds(self, input_dim: int) -> dict[str, tuple[float, float]]:
        return {}

    def train_box(self, input_dim: int) -> dict[str, tuple[float, float]]:
        return {}

    @abstractmethod
    def __call__(self, z: np.ndarray, params: Mapping[str, np.ndarray]) -> np.ndarray:
        """m_r(z) (n,) for standardised inputs z (n, d)."""

    @abstractmethod
    def torch(self, z: torch.Tensor, params: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """m_r(z) on torch tensors, differentiable in ``params`` (the training loss)."""

    def affine(self, params: Mapping[str, np.ndarray], input_dim: int) -> tuple[float, np.ndarray] | None:
        """(w₀, w) with m_r(z) = w₀ + wᵀz, or None for a mean that is not affine."""
        return None


@dataclass(frozen=True)
class ZeroMean(Mean):
    """m_r = 0: the paper's literal model."""

    name = "zero"

    def __call__(self, z: np.ndarray, params: Mapping[str, np.ndarray]) -> np.ndarray:
        return np.zeros(z.shape[0])

    def torch(self, z: torch.Tensor, params: Mapping[str, torch.Tensor]) -> torch.Tensor:
        return torch.zeros(z.shape[0], dtype=z.dtype)

    def affine(self, params: Mapping[str, np.ndarray], input_dim: int) -> tuple[float, np.ndarray]:
        return 0.0, np.zeros(input_dim)

    def batched_residual(self, params: Mapping[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """t − m_r(z) of V minibatches (V, b)."""
        return t

    def batched_gradient(self, alpha: torch.Tensor, z: torch.Tensor) -> dict[str, torch.Tensor]:
        """∂L/∂θ of the scaled NLL from α = K⁻¹r (V, b): no parameters."""
        return {}


@dataclass(frozen=True)
class LinearMean(Mean):
    """m_r(z) = w₀ + wᵀz, weights ``mean_weights`` (d+1,) shared by the federation."""

    name = "linear"

    def initial_params(self, input_dim: int) -> dict[str, np.ndarray]:
        return {"mean_weights": np.zeros(input_dim + 1)}

    def param_bounds(self, input_dim: int) -> dict[str, tuple[float, float]]:
        return {"mean_weights": (-WEIGHT_BOUND, WEIGHT_BOUND)}

    def train_box(self, input_dim: int) -> dict[str, tuple[float, float]]:
        return {"mean_weights": WEIGHT_BOX}

    def __call__(self, z: np.ndarray, params: Mapping[str, np.ndarray]) -> np.ndarray:
        w = params["mean_weights"]
        return w[0] + z @ w[1:]

    def torch(self, z: torch.Tensor, params: Mapping[str, torch.Tensor]) -> torch.Tensor:
        w = params["mean_weights"]
        return w[0] + z @ w[1:]

    def affine(self, params: Mapping[str, np.ndarray], input_dim: int) -> tuple[float, np.ndarray]:
        w = params["mean_weights"]
        return w[0], w[1:]

    def batched_residual(self, params: Mapping[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        w = params["mean_weights"]  # (V, d + 1)
        return t - w[:, :1] - torch.bmm(z, w[:, 1:, None])[:, :, 0]

    def batched_gradient(self, alpha: torch.Tensor, z: torch.Tensor) -> dict[str, torch.Tensor]:
        """∂L/∂w = −[Σ_i α_i, Zᵀα] / b."""
        b = z.shape[1]
        return {"mean_weights": -torch.cat([alpha.sum(1, keepdim=True), torch.bmm(alpha[:, None, :], z)[:, 0, :]], 1) / b}


MEANS: dict[str, type[Mean]] = {"zero": ZeroMean, "linear": LinearMean}  # GPSpec.mean → the GP's own mean


def gp_mean(name: str) -> Mean:
    """The GP's own mean a model file names (``GPSpec.mean``)."""
    if name not in MEANS:
        raise ValueError(f"GP mean must be one of {', '.join(repr(n) for n in MEANS)}, got {name!r}")
    return MEANS[name]()


class FixedMean(ABC):
    """m(z), a fixed mean under the GP (standardised target units), never shared; see the module docstring.

    A subclass gives ``__call__`` (numpy) and ``torch``; a car's law also ``with_law`` and the file's
    payload (:class:`~federated.model.kinds.physics_mean.LawMean`)."""

    kind = "gp_physics"  # the model file's kind
    targets = "cond_r"  # the file's name of the GP's conditioning targets, t − m(z)
    law = None  # the car's calibrated law, when the mean is one
    identity = False  # whether t̂ is the GP's posterior mean itself (only NO_FIXED_MEAN)

    @abstractmethod
    def __call__(self, z: np.ndarray) -> np.ndarray:
        """m(z) (n,) for standardised inputs z (n, d)."""

    @abstractmethod
    def torch(self, z: torch.Tensor) -> torch.Tensor:
        """m(z) on torch tensors (the training targets)."""

    def check(self, features: FeatureSpec, residual_scale: float, residual_variance: str) -> None:
        """Raise ValueError if a model of ``features`` cannot have this mean with these options."""
        if not features.dynamic:
            raise ValueError("the calibrated prior mean needs the dynamic preset")

    def residual(self, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The GP's targets: t − m(z)."""
        return t - self(z)

    def residual_torch(self, z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return t - self.torch(z)

    def predictive_mean(self, z: np.ndarray, r: np.ndarray, residual_scale: float) -> np.ndarray:
        """t̂ = m(z) + c_r·r from the GP's posterior mean r at z."""
        return self(z) + residual_scale * r

    def needs_gp(self, residual_scale: float, residual_variance: str) -> bool:
        """Whether the predictive needs the GP at all (not for c_r = 0 under ``"scaled"``: the mean alone)."""
        return not (residual_scale == 0.0 and residual_variance == "scaled")

    def predictive(self, z: np.ndarray, gp: tuple[np.ndarray, np.ndarray] | None, residual_scale: float,
                   residual_variance: str) -> tuple[np.ndarray, np.ndarray]:
        """(mean, variance without the noise term) from the GP's (posterior mean, latent variance) at z
        (None when :meth:`needs_gp` is False)."""
        if gp is None:  # the mean alone, exact and O(d) a point
            return self(z), np.zeros(z.shape[0])
        c = residual_scale
        r_mean, r_var = gp
        mean = self(z) if c == 0.0 else self(z) + c * r_mean
        return mean, r_var if residual_variance == "epistemic" else c * c * r_var

    def unexplained_var(self, gp, residual_scale: float, cond_z: np.ndarray, cond_r: np.ndarray) -> float:
        """σ_u² = max(σ_ε², s_c²), s_c² = (1/M) Σ_j (r_j − c_r·r̄(z_j))² over the conditioning set (z_j, r_j):
        the mean squared residual the scaled model leaves on training data (standardised units²). With
        c_r < 1 the part (1 − c_r)·r̄ the model does not add stays in it; c_r = 0 gives the mean's own
        training residual, c_r = 1 the GP's noise σ_ε² (s_c² ≤ σ_ε² in-sample as a rule)."""
        left = cond_r - residual_scale * gp(cond_z)
        return max(gp.noise_var, float(np.mean(left ** 2)))

    def with_law(self, law) -> "FixedMean":
        """The same mean with another car's law."""
        raise ValueError("with_law needs a model with a law prior mean")

    def to_payload(self) -> dict:
        """The model file's fields of the mean."""
        raise ValueError(f"a model file holds a car's law as its fixed mean, not a {type(self).__name__}")

    def payload(self, residual_scale: float, residual_variance: str) -> dict:
        """The model file's fields under this mean: the mean's and c_r (+ the variance mode when not "scaled")."""
        out = {**self.to_payload(), "residual_scale": residual_scale}
        if residual_variance != "scaled":
            out["residual_variance"] = residual_variance
        return out


class NoFixedMean(FixedMean):
    """No fixed mean: the paper's GP (kind ``"gp"``), t̂ = r̄, noise σ_ε², c_r = 1."""

    kind = "gp"
    targets = "cond_t"
    identity = True

    def __call__(self, z: np.ndarray) -> np.ndarray:
        return np.zeros(np.atleast_2d(z).shape[0])

    def torch(self, z: torch.Tensor) -> torch.Tensor:
        return torch.zeros(z.shape[0], dtype=z.dtype)

    def check(self, features: FeatureSpec, residual_scale: float, residual_variance: str) -> None:
        if residual_scale != 1.0 or residual_variance != "scaled":
            raise ValueError("residual_scale and residual_variance need a law prior mean")

    def residual(self, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        return t

    def residual_torch(self, z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return t

    def predictive_mean(self, z: np.ndarray, r: np.ndarray, residual_scale: float) -> np.ndarray:
        return r

    def needs_gp(self, residual_scale: float, residual_variance: str) -> bool:
        return True

    def predictive(self, z: np.ndarray, gp: tuple[np.ndarray, np.ndarray] | None, residual_scale: float,
                   residual_variance: str) -> tuple[np.ndarray, np.ndarray]:
        return gp

    def unexplained_var(self, gp, residual_scale: float, cond_z: np.ndarray, cond_r: np.ndarray) -> float:
        return gp.noise_var

    def payload(self, residual_scale: float, residual_variance: str) -> dict:
        return {}


NO_FIXED_MEAN = NoFixedMean()
