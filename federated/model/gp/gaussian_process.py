"""Gaussian-process driver model (paper §4.1), hand-written in torch float64.

Model, in standardised coordinates (:mod:`federated.model.features`):

    f ~ GP(m, c),   c(z, z') = σ_o² · exp(−½ Σ_d (z_d − z'_d)² / l_d²),   t = f(z) + ε,  ε ~ N(0, σ_ε²)

with ARD length scales l (one per input) and a prior mean m that is either
- ``zero``: m = 0, the paper's literal model; or
- ``linear``: m(z) = w₀ + Σ_d w_d z_d, weights shared by the federation so that the
  function itself (e.g. the linear ACC law, or speed ≈ leader speed) transfers between
  vehicles while the GP models each vehicle's residual locally.

Parameters (``dict[str, torch.Tensor]``, the record that is trained, shared and averaged):
``log_sigma_o`` (1,), ``log_lengthscale`` (d,), ``log_sigma_eps`` (1,) and, for the linear
mean, ``mean_weights`` (d+1,). Hyperparameters are kept and **averaged in log space**:
that is the unconstrained space the optimiser steps in, so FedAvg averages exactly the
iterates of Algorithm 2; an average of logs is a geometric mean, always a valid positive
value and invariant to the units of σ and l. Nothing else (no cached matrices) is shared.

Loss: the scaled negative log marginal likelihood of a (mini)batch of n points,

    L(θ) = −(1/n) log p(t | Z, θ) = (1/n) [½ rᵀ K⁻¹ r + Σ log diag(chol K) + (n/2) log 2π],

with r = t − m(Z) and K = C(Z, Z) + (σ_ε² + jitter) I, computed by Cholesky (O(n³)).

Prediction conditions on a **capped** set of at most ``cond_cap`` (default 512) of the
vehicle's own training points, chosen deterministically as evenly spaced indices over the
time-ordered data (``np.linspace``). The Cholesky factor and K⁻¹r are computed once when
the set is fixed, so a prediction costs O(cond_cap · d) per point.

Predictive variance (:meth:`GPPredictor.variance`), exact for the same conditioning set Z
(M points), with K = C(Z, Z) + (σ_ε² + jitter) I = L Lᵀ and k* = C(z*, Z):

    var f(z*) = σ_o² − k*ᵀ K⁻¹ k* = σ_o² − ‖L⁻¹ k*‖²,      var y(z*) = var f(z*) + σ_ε² + jitter,

one triangular solve against the stored factor, O(M²) per point, vectorised over points
(torch, so ``torch.set_num_threads(1)`` holds: on the shared 2-core machine numpy's
threaded OpenBLAS took 16 ms for a 512 × 32 solve, single-threaded torch 0.43 ms).
The mean path (``__call__``, the replay's fast path) never touches it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

DTYPE = torch.float64
JITTER = 1e-6  # added to the noise variance for numerical safety (standardised units²)
# Box in which a parameter is plausible at all; a reply outside is rejected (strategy).
LOG_BOUND = 12.0  # |log σ|, |log l| ≤ 12 (a factor e¹² ≈ 1.6e5 in standardised units)
WEIGHT_BOUND = 1.0e3  # |w| in standardised units
# Box that training projects onto after every step (strictly inside the one above, so an
# honest vehicle never sends a rejected reply). The noise floor σ_ε ≥ 1e-3 (standardised:
# 5 mm/s of speed, 1e-3 m/s² of acceleration) matters on noise-free simulated data: there
# the likelihood keeps improving as σ_ε → 0 until the jitter dominates, and Adam, which
# normalises the vanishing gradient, would walk log σ_ε down without end.
TRAIN_BOX = {
    "log_sigma_o": (-7.0, 7.0),
    "log_lengthscale": (-7.0, 7.0),
    "log_sigma_eps": (math.log(1e-3), math.log(10.0)),
    "mean_weights": (-100.0, 100.0),
}


@dataclass(frozen=True)
class GPSpec:
    """Structure of a GP model: input dimension, mean kind, prediction cap."""

    input_dim: int
    mean: str = "zero"  # "zero" | "linear"
    cond_cap: int = 512

    def __post_init__(self) -> None:
        if self.mean not in ("zero", "linear"):
            raise ValueError(f"GP mean must be 'zero' or 'linear', got {self.mean!r}")
        if self.input_dim < 1 or self.cond_cap < 1:
            raise ValueError("GP input_dim and cond_cap must be >= 1")


def initial_params(spec: GPSpec) -> dict[str, np.ndarray]:
    """θ₀: σ_o = 1, l = 1, σ_ε = 0.1 (standardised units), zero mean weights."""
    params = {
        "log_sigma_o": np.zeros(1),
        "log_lengthscale": np.zeros(spec.input_dim),
        "log_sigma_eps": np.full(1, math.log(0.1)),
    }
    if spec.mean == "linear":
        params["mean_weights"] = np.zeros(spec.input_dim + 1)
    return params


def param_bounds(spec: GPSpec) -> dict[str, tuple[float, float]]:
    """Plausible range of every shared parameter (used to reject wild replies)."""
    bounds = {name: (-LOG_BOUND, LOG_BOUND) for name in ("log_sigma_o", "log_lengthscale", "log_sigma_eps")}
    if spec.mean == "linear":
        bounds["mean_weights"] = (-WEIGHT_BOUND, WEIGHT_BOUND)
    return bounds


def train_box(spec: GPSpec) -> dict[str, tuple[float, float]]:
    """The box training projects every parameter onto (see TRAIN_BOX)."""
    return {k: TRAIN_BOX[k] for k in initial_params(spec)}


def rbf(z1: torch.Tensor, z2: torch.Tensor, log_sigma_o: torch.Tensor, log_lengthscale: torch.Tensor) -> torch.Tensor:
    """σ_o² exp(−½ ‖(z1 − z2)/l‖²) for all pairs, shape (n1, n2)."""
    a = z1 / torch.exp(log_lengthscale)
    b = z2 / torch.exp(log_lengthscale)
    sq = (a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2.0 * a @ b.T
    return torch.exp(2.0 * log_sigma_o) * torch.exp(-0.5 * sq.clamp_min(0.0))


def prior_mean(z: torch.Tensor, params: dict[str, torch.Tensor]) -> torch.Tensor:
    """m(z): 0, or w₀ + wᵀz for the linear mean."""
    w = params.get("mean_weights")
    if w is None:
        return torch.zeros(z.shape[0], dtype=z.dtype)
    return w[0] + z @ w[1:]


def noise_var(params: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.exp(2.0 * params["log_sigma_eps"]) + JITTER


def scaled_nll(params: dict[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """−(1/n) log p(t | z, θ), a scalar tensor (differentiable in ``params``)."""
    n = z.shape[0]
    K = rbf(z, z, params["log_sigma_o"], params["log_lengthscale"])
    K = K + noise_var(params) * torch.eye(n, dtype=z.dtype)
    L = torch.linalg.cholesky(K)
    r = (t - prior_mean(z, params))[:, None]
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
    """Posterior of a fitted GP, numpy only: mean cheap per call (O(M·d) per point).

    Built from parameters and a conditioning set; ``__call__(z)`` returns the posterior
    mean in standardised target units for standardised inputs ``z`` (n, d);
    ``variance(z, noise=)`` the predictive variance (standardised units², O(M²) per point).
    """

    def __init__(self, params: dict[str, np.ndarray], cond_z: np.ndarray, cond_t: np.ndarray):
        self.log_sigma_o = float(params["log_sigma_o"][0])
        self.inv_l = np.exp(-np.asarray(params["log_lengthscale"], dtype=np.float64))
        self.weights = None if "mean_weights" not in params else np.asarray(params["mean_weights"], dtype=np.float64)
        tp = {k: torch.as_tensor(v, dtype=DTYPE) for k, v in params.items()}
        z = torch.as_tensor(cond_z, dtype=DTYPE)
        t = torch.as_tensor(cond_t, dtype=DTYPE)
        with torch.no_grad():
            K = rbf(z, z, tp["log_sigma_o"], tp["log_lengthscale"]) + noise_var(tp) * torch.eye(z.shape[0], dtype=DTYPE)
            L = torch.linalg.cholesky(K)
            r = (t - prior_mean(z, tp))[:, None]
            self.alpha = torch.cholesky_solve(r, L)[:, 0].numpy()
        self.chol = L  # lower Cholesky factor of K (M, M), torch: the variance's solve obeys torch's thread count
        self.noise_var = float(noise_var(tp)[0])  # σ_ε² + jitter, standardised units²
        self.cond_scaled = np.asarray(cond_z, dtype=np.float64) * self.inv_l
        self.cond_sq = (self.cond_scaled**2).sum(-1)
        self.var_o = math.exp(2.0 * self.log_sigma_o)
        self._torch: tuple | None = None

    def mean(self, z: np.ndarray) -> np.ndarray:
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))
        if self.weights is None:
            return np.zeros(z.shape[0])
        return self.weights[0] + z @ self.weights[1:]

    def __call__(self, z: np.ndarray) -> np.ndarray:
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))
        a = z * self.inv_l
        sq = (a * a).sum(-1)[:, None] + self.cond_sq[None, :] - 2.0 * a @ self.cond_scaled.T
        k = self.var_o * np.exp(-0.5 * np.maximum(sq, 0.0))
        return self.mean(z) + k @ self.alpha

    def variance(self, z: np.ndarray, noise: bool = True) -> np.ndarray:
        """Predictive variance (standardised units², shape (n,)): of y = f + ε if ``noise``, else of f.

        var f = σ_o² − ‖L⁻¹k*‖² (clipped at 0 against round-off), var y = var f + σ_ε² + jitter.
        """
        return self.mean_and_variance(z, noise)[1]

    def mean_and_variance(self, z: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(posterior mean, predictive variance) in standardised units, one kernel evaluation (torch)."""
        z = np.atleast_2d(np.asarray(z, dtype=np.float64))
        if self._torch is None:  # the conditioning set as torch tensors, made on first use
            self._torch = tuple(torch.from_numpy(np.ascontiguousarray(a)) for a in
                                (self.inv_l, self.cond_scaled.T, self.cond_sq, self.alpha))
        inv_l, cond_t, cond_sq, alpha = self._torch
        # The sampled rollouts call this once a step on a few dozen rows, where each torch op's
        # fixed cost (µs) outweighs its arithmetic: the kernel and the variance are updated in
        # place (the same IEEE operations in the same order as σ_o²·exp(−½·max(0, |a|² + |c|² −
        # 2a·c)) and σ_o² − Σ v², so every value is bit-identical; −20 % of this call at n = 40).
        with torch.no_grad():
            a = torch.from_numpy(z) * inv_l
            two_ac = (a @ cond_t).mul_(2.0)
            k = ((a * a).sum(-1)[:, None] + cond_sq).sub_(two_ac)  # squared scaled distances (n, M)
            k.clamp_min_(0.0).mul_(-0.5).exp_().mul_(self.var_o)  # (n, M) kernel, in place
            v = torch.linalg.solve_triangular(self.chol, k.T, upper=False)
            latent = v.mul_(v).sum(0).neg_().add_(self.var_o).clamp_min_(0.0).numpy()
            mean = self.mean(z) + (k @ alpha).numpy()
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
        shapes = {p.cond_scaled.shape for p in self.predictors}
        if len(shapes) != 1:
            raise ValueError(f"GPStack needs conditioning sets of one shape, got {sorted(shapes)}")
        # each method's stacked arrays, made on its first call (the variance's (P, M, M) factors are
        # the large part, and a mean rollout of many models never needs them)
        self._torch: tuple | None = None
        self._numpy: tuple | None = None

    def mean_and_variance(self, z: np.ndarray, noise: bool = True) -> list[tuple[np.ndarray, np.ndarray]]:
        """``[(mean, variance)]`` of each predictor on its block ``z[i]`` of ``z`` (P, n, d), standardised units."""
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 3 or z.shape[0] != len(self.predictors):
            raise ValueError(f"GPStack of {len(self.predictors)} predictors needs inputs (P, n, d), got {z.shape}")
        if z.shape[1] < STACK_MIN_ROWS:
            return [p.mean_and_variance(zi, noise) for p, zi in zip(self.predictors, z)]
        if self._torch is None:
            ps = self.predictors
            self._torch = (torch.from_numpy(np.stack([p.inv_l for p in ps]))[:, None, :],  # (P, 1, d)
                           torch.from_numpy(np.stack([p.cond_scaled.T for p in ps])),  # (P, d, M)
                           torch.from_numpy(np.stack([p.cond_sq for p in ps]))[:, None, :],  # (P, 1, M)
                           torch.stack([p.chol for p in ps]),  # (P, M, M)
                           torch.tensor([p.var_o for p in ps], dtype=DTYPE),  # (P,)
                           [torch.from_numpy(np.ascontiguousarray(p.alpha)) for p in ps])
        inv_l, cond_t, cond_sq, chol, var_o, alpha = self._torch
        with torch.no_grad():  # the steps of GPPredictor.mean_and_variance, batched over P
            a = torch.from_numpy(z) * inv_l
            two_ac = torch.bmm(a, cond_t).mul_(2.0)
            k = ((a * a).sum(-1)[:, :, None] + cond_sq).sub_(two_ac)
            k.clamp_min_(0.0).mul_(-0.5).exp_().mul_(var_o[:, None, None])
            v = torch.linalg.solve_triangular(chol, k.transpose(1, 2), upper=False)
            latent = v.mul_(v).sum(1).neg_().add_(var_o[:, None]).clamp_min_(0.0).numpy()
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
        if self._numpy is None:
            ps = self.predictors
            d = z.shape[2]
            # the prior mean w0 + z·w, zero weights for a zero-mean predictor (0 + z·0 is +0 exactly, as its zeros)
            w = np.stack([np.zeros(d + 1) if p.weights is None else p.weights for p in ps])
            self._numpy = (np.stack([p.inv_l for p in ps])[:, None, :], np.stack([p.cond_scaled.T for p in ps]),
                           np.stack([p.cond_sq for p in ps])[:, None, :],
                           np.array([p.var_o for p in ps])[:, None, None], np.stack([p.alpha for p in ps])[:, :, None],
                           w[:, :1], np.ascontiguousarray(w[:, 1:, None]))
        inv_l, cond_t, cond_sq, var_o, alpha, w0, w = self._numpy
        a = z * inv_l
        sq = (a * a).sum(-1)[:, :, None] + cond_sq - np.matmul(2.0 * a, cond_t)
        k = var_o * np.exp(-0.5 * np.maximum(sq, 0.0))
        return (w0 + np.matmul(z, w)[:, :, 0]) + np.matmul(k, alpha)[:, :, 0]
