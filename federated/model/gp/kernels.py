"""The GP's covariance function as an object (GPyTorch's shape): :class:`Kernel`, and :class:`RBF`, the paper's.

A kernel c(z, z') of standardised inputs z (:mod:`federated.model.features`) owns its entries of the
shared record (trained, sent and averaged like every parameter) and gives every path of the GP its
form of the one formula:

- :meth:`Kernel.matrix`: the (n1, n2) matrix in torch, differentiable: the autograd loss
  (:func:`~federated.model.gp.gaussian_process.scaled_nll`) and the conditioning set's factor;
- :meth:`Kernel.cross`: k(·, Z) against a fixed conditioning set Z (M, d), prepared once
  (:class:`CrossKernel`): ``numpy(z)`` for the posterior mean, ``torch(z)`` for the mean and the
  variance, ``variance`` = k(z, z), the prior variance of a stationary kernel.

Optional pieces; a kernel without them still works, through a fallback with the same model:

- ``CrossKernel.stack(crosses)``: several conditioning sets evaluated as one batch
  (:class:`~federated.model.gp.gaussian_process.GPStack`; else one predictor at a time);
- ``Kernel.batched_matrix`` and ``Kernel.batched_gradient``: the kernels of V minibatches in one
  buffer and the gradient in closed form (:mod:`federated.model.gp.batched_training`; else each
  model is trained alone, through autograd);
- ``CrossKernel.design(centers, scales)``: k(z(x), Z) = f·exp(X·B), linear exponents in the design
  rows X = [x, x∘x, 1] of raw inputs x (the replay's fast path,
  :mod:`federated.replay.learned_controller`; else the model's own ``predict``).

A user's kernel is one subclass of :class:`Kernel` with ``initial_params``, ``param_bounds``,
``train_box`` and ``matrix`` (tests/test_gp_parts.py trains, predicts and rolls out a Matérn 5/2).
A model file implies the RBF kernel (it has no field for another): a model of another kernel
trains, federates and predicts, but is not saved.

:class:`RBF`, ARD, parameters ``log_sigma_o`` (1,) and ``log_lengthscale`` (d,):

    c(z, z') = σ_o² · exp(−½ Σ_d (z_d − z'_d)² / l_d²) = σ_o² · exp(−½ (‖a‖² + ‖a'‖² − 2 a·a')),   a = z/l,

the squared distance clipped at 0 against round-off. Each method below keeps the floating-point
operations, and their order, of the path it serves, so every value is what that path computed
when it wrote the formula itself.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

DTYPE = torch.float64
LOG_BOUND = 12.0  # |log σ|, |log l| ≤ 12 plausible at all (a factor e¹² ≈ 1.6e5 in standardised units)
LOG_BOX = (-7.0, 7.0)  # the box training projects log σ_o and log l onto (strictly inside LOG_BOUND)


class Kernel(ABC):
    """A stationary covariance c(z, z') of standardised inputs whose parameters are shared-record entries.

    Subclasses give ``initial_params``, ``param_bounds``, ``train_box`` and ``matrix``; the rest has
    a default through ``matrix`` (see the module docstring for the optional pieces)."""

    in_file = False  # whether a model file can hold it (files imply the RBF kernel)

    @abstractmethod
    def initial_params(self, input_dim: int) -> dict[str, np.ndarray]:
        """θ₀ of the kernel's parameters (their names and shapes in the record)."""

    @abstractmethod
    def param_bounds(self, input_dim: int) -> dict[str, tuple[float, float]]:
        """The plausible range of each parameter (a reply outside is rejected)."""

    @abstractmethod
    def train_box(self, input_dim: int) -> dict[str, tuple[float, float]]:
        """The box training projects each parameter onto (inside ``param_bounds``)."""

    @abstractmethod
    def matrix(self, params: Mapping[str, torch.Tensor], z1: torch.Tensor, z2: torch.Tensor) -> torch.Tensor:
        """c(z1_i, z2_j) for all pairs, shape (n1, n2), differentiable in ``params``."""

    def cross(self, params: Mapping[str, np.ndarray], cond_z: np.ndarray) -> "CrossKernel":
        """k(·, Z) at ``params`` against the conditioning set ``cond_z`` (M, d)."""
        return CrossKernel(self, params, cond_z)


class CrossKernel:
    """k(·, Z) of a kernel at fixed parameters against a conditioning set Z (M, d), through ``Kernel.matrix``.

    ``numpy(z)`` and ``torch(z)``: the (n, M) matrix for standardised inputs z (n, d) (float64, 2-D;
    the torch result is the caller's to modify); ``variance``: k(z, z); ``shape``: (M, d)."""

    stack = None  # classmethod (crosses) -> a stacked cross kernel; None: GPStack runs one predictor at a time
    design = None  # (centers, scales) -> (B, f), k = f·exp(X·B); None: the replay runs the model's predict

    def __init__(self, kernel: Kernel, params: Mapping[str, np.ndarray], cond_z: np.ndarray):
        self.kernel = kernel
        self.params = {k: torch.as_tensor(np.asarray(v, dtype=np.float64), dtype=DTYPE) for k, v in params.items()}
        self.cond = torch.as_tensor(np.asarray(cond_z, dtype=np.float64), dtype=DTYPE)
        self.shape = tuple(self.cond.shape)
        with torch.no_grad():
            origin = torch.zeros(1, self.shape[1], dtype=DTYPE)
            self.variance = float(kernel.matrix(self.params, origin, origin)[0, 0])

    def torch(self, z: np.ndarray) -> torch.Tensor:
        with torch.no_grad():
            return self.kernel.matrix(self.params, torch.from_numpy(np.ascontiguousarray(z)), self.cond)

    def numpy(self, z: np.ndarray) -> np.ndarray:
        return self.torch(z).numpy()


@dataclass(frozen=True)
class RBF(Kernel):
    """The squared-exponential kernel with one length scale per input (ARD); see the module docstring."""

    in_file = True

    def initial_params(self, input_dim: int) -> dict[str, np.ndarray]:
        """σ_o = 1, l = 1 (standardised units)."""
        return {"log_sigma_o": np.zeros(1), "log_lengthscale": np.zeros(input_dim)}

    def param_bounds(self, input_dim: int) -> dict[str, tuple[float, float]]:
        return {name: (-LOG_BOUND, LOG_BOUND) for name in ("log_sigma_o", "log_lengthscale")}

    def train_box(self, input_dim: int) -> dict[str, tuple[float, float]]:
        return {"log_sigma_o": LOG_BOX, "log_lengthscale": LOG_BOX}

    def matrix(self, params: Mapping[str, torch.Tensor], z1: torch.Tensor, z2: torch.Tensor) -> torch.Tensor:
        """σ_o² exp(−½ ‖(z1 − z2)/l‖²) for all pairs, shape (n1, n2)."""
        log_lengthscale = params["log_lengthscale"]
        a = z1 / torch.exp(log_lengthscale)
        b = z2 / torch.exp(log_lengthscale)
        sq = (a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2.0 * a @ b.T
        return torch.exp(2.0 * params["log_sigma_o"]) * torch.exp(-0.5 * sq.clamp_min(0.0))

    def cross(self, params: Mapping[str, np.ndarray], cond_z: np.ndarray) -> "RBFCross":
        return RBFCross(params, cond_z)

    # -- the closed-form fleet trainer (federated.model.gp.batched_training) -------------------------
    def batched_matrix(self, params: Mapping[str, torch.Tensor], z: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """The kernels C (V, b, b) of V minibatches ``z`` (V, b, d) at stacked ``params`` (V, ·) into ``out``;
        returns the scaled inputs a = z/l (V, b, d) that :meth:`batched_gradient` reads.

        C_ij = σ_o² exp(−½‖a_i − a_j‖²) = exp(a_i·a_j + u_i + u_j), u = log σ_o − ½‖a‖²: one bmm, one exp."""
        V, b, _ = z.shape
        a = z / torch.exp(params["log_lengthscale"])[:, None, :]
        u = params["log_sigma_o"] - 0.5 * (a * a).sum(-1)
        ones = torch.ones(V, b, 1, dtype=DTYPE)
        left = torch.cat([a, u[:, :, None], ones], 2)
        right = torch.cat([a, ones, u[:, :, None]], 2).transpose(1, 2).contiguous()
        torch.bmm(left, right, out=out)
        out.exp_()
        return a

    def batched_gradient(self, params: Mapping[str, torch.Tensor], a: torch.Tensor, C: torch.Tensor, W: torch.Tensor,
                         symmetric_product: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> dict[str, torch.Tensor]:
        """∂L/∂(log σ_o, log l) (V, ·) of the scaled NLL L of b points, from W = K⁻¹ − ααᵀ held in one triangle
        of ``W`` (overwritten), the kernels ``C`` and the scaled inputs ``a``; ``symmetric_product(S, X)`` is
        S·X for the V symmetric matrices held the same way. With M = W ∘ C:

            ∂L/∂log σ_o = Σ_ij M_ij / b,   ∂L/∂log l_d = (Σ_i a_id² Σ_j M_ij − Σ_ij a_id M_ij a_jd) / b."""
        V, b, d = a.shape
        W.mul_(C)  # M = W ∘ C
        ma = symmetric_product(W, torch.cat([a, torch.ones(V, b, 1, dtype=DTYPE)], 2))  # [M a, M 1] (V, b, d + 1)
        rows = ma[:, :, d]  # Σ_j M_ij
        return {"log_sigma_o": rows.sum(1)[:, None] / b,
                "log_lengthscale": ((a * a) * rows[:, :, None] - a * ma[:, :, :d]).sum(1) / b}


class RBFCross(CrossKernel):
    """k(·, Z) of the RBF kernel: the conditioning set scaled once, a_j = z_j/l and ‖a_j‖²."""

    def __init__(self, params: Mapping[str, np.ndarray], cond_z: np.ndarray):
        self.inv_l = np.exp(-np.asarray(params["log_lengthscale"], dtype=np.float64))
        self.cond_scaled = np.asarray(cond_z, dtype=np.float64) * self.inv_l  # (M, d): a_j
        self.cond_sq = (self.cond_scaled**2).sum(-1)
        self.variance = math.exp(2.0 * float(params["log_sigma_o"][0]))  # σ_o²
        self.shape = self.cond_scaled.shape
        self._torch: tuple | None = None

    def numpy(self, z: np.ndarray) -> np.ndarray:
        a = z * self.inv_l
        sq = (a * a).sum(-1)[:, None] + self.cond_sq[None, :] - 2.0 * a @ self.cond_scaled.T
        return self.variance * np.exp(-0.5 * np.maximum(sq, 0.0))

    def torch(self, z: np.ndarray) -> torch.Tensor:
        """In place: the sampled rollouts call this once a step on a few dozen rows, where each torch op's
        fixed cost (µs) outweighs its arithmetic (the same IEEE operations in the same order as
        σ_o²·exp(−½·max(0, |a|² + |c|² − 2a·c)): every value bit-identical to the out-of-place form)."""
        if self._torch is None:  # the conditioning set as torch tensors, made on first use
            self._torch = tuple(torch.from_numpy(np.ascontiguousarray(x)) for x in
                                (self.inv_l, self.cond_scaled.T, self.cond_sq))
        inv_l, cond_t, cond_sq = self._torch
        a = torch.from_numpy(z) * inv_l
        two_ac = (a @ cond_t).mul_(2.0)
        k = ((a * a).sum(-1)[:, None] + cond_sq).sub_(two_ac)  # squared scaled distances (n, M)
        return k.clamp_min_(0.0).mul_(-0.5).exp_().mul_(self.variance)

    @classmethod
    def stack(cls, crosses: Sequence["RBFCross"]) -> "RBFStack":
        return RBFStack(crosses)

    def design(self, centers: np.ndarray, scales: np.ndarray) -> tuple[np.ndarray, float]:
        """(B (2d+1, M), σ_o²) with k(z(x), Z) = σ_o²·exp(X·B) for the design rows X = [x, x∘x, 1] of raw
        inputs x, z = (x − c)/s. Writing a = x∘w − b (w = 1/(s∘l), b = c∘w) and expanding the square:

            −½‖a − a_j‖² = x·(w∘(a_j + b)) + (x∘x)·(−½ w∘w) + (−b·a_j − ½‖a_j‖² − ½‖b‖²),

        exact to ~1e-15·‖a‖² (a difference of terms of that size)."""
        w = self.inv_l / scales
        b = centers * w
        cond = self.cond_scaled  # (M, d): a_j
        d = cond.shape[1]
        exponents = np.empty((2 * d + 1, cond.shape[0]))
        exponents[:d] = w[:, None] * (cond + b).T
        exponents[d:2 * d] = (-0.5 * w * w)[:, None]
        exponents[2 * d] = -(cond @ b) - 0.5 * self.cond_sq - 0.5 * float(b @ b)
        return exponents, self.variance


class RBFStack:
    """P :class:`RBFCross` of one shape (M, d) as one batch: ``torch(z)``, ``numpy(z)`` (P, n, M) for inputs
    z (P, n, d); ``variance`` (P,) as a tensor. Each block's values are those of its own cross kernel
    (the same IEEE operations per element; below a few rows torch's batched product differs in the last
    bits: :data:`~federated.model.gp.gaussian_process.STACK_MIN_ROWS`)."""

    def __init__(self, crosses: Sequence[RBFCross]):
        self.crosses = list(crosses)
        self.variance = torch.tensor([c.variance for c in self.crosses], dtype=DTYPE)  # (P,)
        self._torch: tuple | None = None  # each backend's stacked arrays, made on its first call
        self._numpy: tuple | None = None

    def torch(self, z: np.ndarray) -> torch.Tensor:
        if self._torch is None:
            cs = self.crosses
            self._torch = (torch.from_numpy(np.stack([c.inv_l for c in cs]))[:, None, :],  # (P, 1, d)
                           torch.from_numpy(np.stack([c.cond_scaled.T for c in cs])),  # (P, d, M)
                           torch.from_numpy(np.stack([c.cond_sq for c in cs]))[:, None, :])  # (P, 1, M)
        inv_l, cond_t, cond_sq = self._torch
        a = torch.from_numpy(z) * inv_l
        two_ac = torch.bmm(a, cond_t).mul_(2.0)
        k = ((a * a).sum(-1)[:, :, None] + cond_sq).sub_(two_ac)
        return k.clamp_min_(0.0).mul_(-0.5).exp_().mul_(self.variance[:, None, None])

    def numpy(self, z: np.ndarray) -> np.ndarray:
        """numpy's stacked matmul runs each block's product as the 2-D one of :meth:`RBFCross.numpy`."""
        if self._numpy is None:
            cs = self.crosses
            self._numpy = (np.stack([c.inv_l for c in cs])[:, None, :], np.stack([c.cond_scaled.T for c in cs]),
                           np.stack([c.cond_sq for c in cs])[:, None, :],
                           np.array([c.variance for c in cs])[:, None, None])
        inv_l, cond_t, cond_sq, var_o = self._numpy
        a = z * inv_l
        sq = (a * a).sum(-1)[:, :, None] + cond_sq - np.matmul(2.0 * a, cond_t)
        return var_o * np.exp(-0.5 * np.maximum(sq, 0.0))
