"""Gaussian-process driver model (paper §4.1), hand-written in torch float64, of a mean and a kernel object.

Model, in standardised coordinates (:mod:`federated.model.features`):

    f ~ GP(m, c),   t = f(z) + ε,  ε ~ N(0, σ_ε²)

with the prior mean m an object of :mod:`federated.model.gp.means` (``zero``: m = 0, the paper's
literal model; ``linear``: m(z) = w₀ + Σ_d w_d z_d, weights shared by the federation so that the
function itself, e.g. the linear ACC law, transfers between vehicles while the GP models each
vehicle's residual locally) and the covariance c one of :mod:`federated.model.gp.kernels` (the
paper's RBF with ARD length scales, c(z, z') = σ_o² · exp(−½ Σ_d (z_d − z'_d)² / l_d²)).

Parameters (``dict[str, torch.Tensor]``, the record that is trained, shared and averaged): the
kernel's (RBF: ``log_sigma_o`` (1,), ``log_lengthscale`` (d,)), the likelihood's ``log_sigma_eps``
(1,) and the mean's (linear: ``mean_weights`` (d+1,)), in that order. Hyperparameters are kept
and **averaged in log space**: that is the unconstrained space the optimiser steps in, so FedAvg
averages exactly the iterates of Algorithm 2; an average of logs is a geometric mean, always a
valid positive value and invariant to the units of σ and l. Nothing else (no cached matrices) is
shared.

Loss: the scaled negative log marginal likelihood of a (mini)batch of n points,

    L(θ) = −(1/n) log p(t | Z, θ) = (1/n) [½ rᵀ K⁻¹ r + Σ log diag(chol K) + (n/2) log 2π],

with r = t − m(Z) and K = C(Z, Z) + (σ_ε² + jitter) I, computed by Cholesky (O(n³)).

Prediction conditions on a **capped** set of at most ``cond_cap`` (default 512) of the
vehicle's own training points, chosen deterministically as evenly spaced indices over the
time-ordered data (``np.linspace``). The Cholesky factor and K⁻¹r are computed once when
the set is fixed, so a prediction costs O(cond_cap · d) per point.

Predictive variance (:meth:`GPPredictor.variance`), exact for the same conditioning set Z
(M points), with K = C(Z, Z) + (σ_ε² + jitter) I = L Lᵀ and k* = C(z*, Z):

    var f(z*) = c(z*, z*) − k*ᵀ K⁻¹ k* = σ_o² − ‖L⁻¹ k*‖²,      var y(z*) = var f(z*) + σ_ε² + jitter,

one triangular solve against the stored factor, O(M²) per point, vectorised over points
(torch, so ``torch.set_num_threads(1)`` holds: on the shared 2-core machine numpy's
threaded OpenBLAS took 16 ms for a 512 × 32 solve, single-threaded torch 0.43 ms).
The mean path (``__call__``, the replay's fast path) never touches it.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from federated.model.gp.kernels import DTYPE, LOG_BOUND, RBF, Kernel
from federated.model.gp.means import LinearMean, Mean, ZeroMean, gp_mean

JITTER = 1e-6  # added to the noise variance for numerical safety (standardised units²)
# The box training projects log σ_ε onto (the kernel's and the mean's parameters: their own
# train_box), strictly inside the plausible box ±LOG_BOUND, so an honest vehicle never sends a
# rejected reply. The noise floor σ_ε ≥ 1e-3 (standardised: 5 mm/s of speed, 1e-3 m/s² of
# acceleration) matters on noise-free simulated data: there the likelihood keeps improving as
# σ_ε → 0 until the jitter dominates, and Adam, which normalises the vanishing gradient, would
# walk log σ_ε down without end.
NOISE_BOX = (math.log(1e-3), math.log(10.0))


@dataclass(frozen=True)
class GPSpec:
    """Structure of a GP model: input dimension, the mean's name in a model file (``means.MEANS``), prediction cap."""

    input_dim: int
    mean: str = "zero"  # "zero" | "linear"
    cond_cap: int = 512

    def __post_init__(self) -> None:
        if self.input_dim < 1 or self.cond_cap < 1:
            raise ValueError("GP input_dim and cond_cap must be >= 1")


def initial_params(spec: GPSpec, mean: Mean | None = None, kernel: Kernel = RBF()) -> dict[str, np.ndarray]:
    """θ₀: the kernel's (RBF: σ_o = 1, l = 1), σ_ε = 0.1 (standardised units), the mean's (zero weights);
    ``mean`` None: the one ``spec.mean`` names."""
    mean = gp_mean(spec.mean) if mean is None else mean
    return {**kernel.initial_params(spec.input_dim), "log_sigma_eps": np.full(1, math.log(0.1)),
            **mean.initial_params(spec.input_dim)}


def param_bounds(spec: GPSpec, mean: Mean | None = None, kernel: Kernel = RBF()) -> dict[str, tuple[float, float]]:
    """Plausible range of every shared parameter (used to reject wild replies)."""
    mean = gp_mean(spec.mean) if mean is None else mean
    return {**kernel.param_bounds(spec.input_dim), "log_sigma_eps": (-LOG_BOUND, LOG_BOUND),
            **mean.param_bounds(spec.input_dim)}


def train_box(spec: GPSpec, mean: Mean | None = None, kernel: Kernel = RBF()) -> dict[str, tuple[float, float]]:
    """The box training projects every parameter onto."""
    mean = gp_mean(spec.mean) if mean is None else mean
    return {**kernel.train_box(spec.input_dim), "log_sigma_eps": NOISE_BOX, **mean.train_box(spec.input_dim)}


def record_mean(params: Mapping) -> Mean:
    """The shipped mean a record holds: linear with ``mean_weights``, else zero."""
    return LinearMean() if "mean_weights" in params else ZeroMean()


def noise_var(params: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.exp(2.0 * params["log_sigma_eps"]) + JITTER


def scaled_nll(params: dict[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor, mean: Mean | None = None,
               kernel: Kernel = RBF()) -> torch.Tensor:
    """−(1/n) log p(t | z, θ), a scalar tensor (differentiable in ``params``); ``mean`` None: :func:`record_mean`."""
    mean = record_mean(params) if mean is None else mean
    n = z.shape[0]
    K = kernel.matrix(params, z, z)
    K = K + noise_var(params) * torch.eye(n, dtype=z.dtype)
    L = torch.linalg.cholesky(K)
    r = (t - mean.torch(z, params))[:, None]
    alpha = torch.cholesky_solve(r, L)
    quad = (r * alpha).sum()
    logdet_half = torch.log(torch.diagonal(L)).sum()
    return (0.5 * quad + logdet_half + 0.5 * n * math.log(2.0 * math.pi)) / n


def conditioning_indices(n: int, cap: int) -> np.ndarray:
    """Deterministic capped subset: ``cap`` evenly spaced indices of ``range(n)`` (all if n ≤ cap)."""
    if n <= cap:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, cap)).astype(np.int64))


class GPPredictor:
    """Posterior of a fitted GP: mean cheap per call (O(M·d) per point, numpy).

    Built from parameters and a conditioning set (``mean`` None: :func:`record_mean`);
    ``__call__(z)`` returns the posterior mean in standardised target units for standardised inputs
    ``z`` (n, d); ``variance(z, noise=)`` the predictive variance (standardised units², O(M²) per
    point). ``cross``: the kernel against the conditioning set (:meth:`Kernel.cross`); ``alpha`` =
    K⁻¹(t − m(Z)); ``chol`` the factor of K; ``affine_mean``: (w₀, w) of an affine mean, else None.
    """

    def __init__(self, params: dict[str, np.ndarray], cond_z: np.ndarray, cond_t: np.ndarray,
                 mean: Mean | None = None, kernel: Kernel = RBF()):
        self.params = {k: np.asarray(v, dtype=np.float64) for k, v in params.items()}
        self.gp_mean = record_mean(params) if mean is None else mean
        self.cross = kernel.cross(self.params, cond_z)
        self.affine_mean = self.gp_mean.affine(self.params, np.shape(cond_z)[1])
        tp = {k: torch.as_tensor(v, dtype=DTYPE) for k, v in params.items()}
        z = torch.as_tensor(cond_z, dtype=DTYPE)
        t = torch.as_tensor(cond_t, dtype=DTYPE)
        with torch.no_grad():
            K = kernel.matrix(tp, z, z) + noise_var(tp) * torch.eye(z.shape[0], dtype=DTYPE)
            L = torch.linalg.cholesky(K)
            r = (t - self.gp_mean.torch(z, tp))[:, None]
            self.alpha = torch.cholesky_solve(r, L)[:, 0].numpy()
        self.chol = L  # lower Cholesky factor of K (M, M), torch: the variance's solve obeys torch's thread count
        self.noise_var = float(noise_var(tp)[0])  # σ_ε² + jitter, standardised units²
        self._alpha_t: torch.Tensor | None = None

    def mean(self, z: np.ndarray) -> np.ndarray:
        """The prior mean m(z) (standardised target units)."""
        return self.gp_mean(np.atleast_2d(np.asarray(z, dtype=np.float64)), self.params)

    def __call__(self, z: np.ndarray) -> np.ndarray:
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))
        return self.mean(z) + self.cross.numpy(z) @ self.alpha

    def variance(self, z: np.ndarray, noise: bool = True) -> np.ndarray:
        """Predictive variance (standardised units², shape (n,)): of y = f + ε if ``noise``, else of f.

        var f = c(z, z) − ‖L⁻¹k*‖² (clipped at 0 against round-off), var y = var f + σ_ε² + jitter.
        """
        return self.mean_and_variance(z, noise)[1]

    def mean_and_variance(self, z: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(posterior mean, predictive variance) in standardised units, one kernel evaluation (torch).

        The sampled rollouts call this once a step on a few dozen rows: the kernel (``cross.torch``)
        and the variance are updated in place (σ_o² − Σ v² in the same IEEE operations and order as
        out of place, bit-identical; −20 % of this call at n = 40)."""
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))
        if self._alpha_t is None:
            self._alpha_t = torch.from_numpy(np.ascontiguousarray(self.alpha))
        with torch.no_grad():
            k = self.cross.torch(z)  # (n, M)
            v = torch.linalg.solve_triangular(self.chol, k.T, upper=False)
            latent = v.mul_(v).sum(0).neg_().add_(self.cross.variance).clamp_min_(0.0).numpy()
            mean = self.mean(z) + (k @ self._alpha_t).numpy()
        return mean, latent + self.noise_var if noise else latent


STACK_MIN_ROWS = 4  # GPStack: fewer rows a block run per predictor (see the class docstring)


class GPStack:
    """Several :class:`GPPredictor` of one conditioning-set shape (M points, d inputs), evaluated as one batch.

    :meth:`mean_and_variance` of P blocks of inputs (one per predictor) runs the kernel, the
    triangular solve and the variance reduction as batched torch ops over the P stacked
    conditioning sets (``(P, M, M)`` factors). A sampled rollout calls its predictors once a
    step on a few dozen rows, where each torch op's fixed cost is a large part of the call;
    stacking a car's methods pays that cost once per step instead of once per method
    (``benchmarks/bench_uncertainty.py``). Every value is bit-identical to each predictor's
    own :meth:`GPPredictor.mean_and_variance` (the same IEEE operations per element; the mean's
    k·α product is taken per block, as a matrix-vector product like the single call's). Below
    :data:`STACK_MIN_ROWS` rows a block torch's batched and single matrix products take
    different kernels (last-bit differences, measured), so such calls run per predictor.
    """

    def __init__(self, predictors) -> None:
        self.predictors = list(predictors)
        if not self.predictors:
            raise ValueError("GPStack needs at least one predictor")
        shapes = {p.cross.shape for p in self.predictors}
        if len(shapes) != 1:
            raise ValueError(f"GPStack needs conditioning sets of one shape, got {sorted(shapes)}")
        # the kernels as one batch (None: a kernel that does not stack, or two kinds of kernel: one
        # predictor at a time); each method's stacked arrays made on its first call (the variance's
        # (P, M, M) factors are the large part, and a mean rollout of many models never needs them)
        kinds = {type(p.cross) for p in self.predictors}
        stack = getattr(kinds.pop(), "stack", None) if len(kinds) == 1 else None
        self.cross = None if stack is None else stack([p.cross for p in self.predictors])
        self._torch: tuple | None = None
        self._numpy: tuple | None = None

    def mean_and_variance(self, z: np.ndarray, noise: bool = True) -> list[tuple[np.ndarray, np.ndarray]]:
        """``[(mean, variance)]`` of each predictor on its block ``z[i]`` of ``z`` (P, n, d), standardised units."""
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 3 or z.shape[0] != len(self.predictors):
            raise ValueError(f"GPStack of {len(self.predictors)} predictors needs inputs (P, n, d), got {z.shape}")
        if z.shape[1] < STACK_MIN_ROWS or self.cross is None:
            return [p.mean_and_variance(zi, noise) for p, zi in zip(self.predictors, z)]
        if self._torch is None:
            ps = self.predictors
            self._torch = (torch.stack([p.chol for p in ps]),  # (P, M, M)
                           [torch.from_numpy(np.ascontiguousarray(p.alpha)) for p in ps])
        chol, alpha = self._torch
        with torch.no_grad():  # the steps of GPPredictor.mean_and_variance, batched over P
            k = self.cross.torch(z)  # (P, n, M)
            v = torch.linalg.solve_triangular(chol, k.transpose(1, 2), upper=False)
            latent = v.mul_(v).sum(1).neg_().add_(self.cross.variance[:, None]).clamp_min_(0.0).numpy()
            out = []
            for i, p in enumerate(self.predictors):
                mean = p.mean(z[i]) + (k[i] @ alpha[i]).numpy()
                out.append((mean, latent[i] + p.noise_var if noise else latent[i]))
        return out

    def means(self, z: np.ndarray) -> np.ndarray:
        """Posterior means (P, n) of each predictor on its block ``z[i]`` of ``z`` (P, n, d), standardised
        units: the numpy steps of :meth:`GPPredictor.__call__` over the stack, bit-identical to each
        predictor's own call at any n (numpy's stacked matmul runs each block's product as a 2-D one)."""
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 3 or z.shape[0] != len(self.predictors):
            raise ValueError(f"GPStack of {len(self.predictors)} predictors needs inputs (P, n, d), got {z.shape}")
        if self.cross is None:
            return np.stack([p(zi) for p, zi in zip(self.predictors, z)])
        if self._numpy is None:
            ps = self.predictors
            affine = [p.affine_mean for p in ps]
            # the prior means w0 + z·w as one product (a zero mean: zero weights, 0 + z·0 is +0 exactly, as its zeros)
            weights = None if any(a is None for a in affine) else (
                np.array([[a[0]] for a in affine]), np.ascontiguousarray(np.stack([a[1] for a in affine])[:, :, None]))
            self._numpy = (np.stack([p.alpha for p in ps])[:, :, None], weights)
        alpha, weights = self._numpy
        k = self.cross.numpy(z)
        if weights is None:
            prior = np.stack([p.mean(zi) for p, zi in zip(self.predictors, z)])
        else:
            prior = weights[0] + np.matmul(z, weights[1])[:, :, 0]
        return prior + np.matmul(k, alpha)[:, :, 0]
