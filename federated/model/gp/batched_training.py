"""Algorithm 2 for a fleet at once: the local steps of V GP models as one batched computation.

:func:`sgd_steps_batched` runs what :func:`federated.model.gp.training.sgd_steps` runs for one
model, for V models side by side, and gives each the same result but for rounding:

- each vehicle's minibatches come from its own generator, seeded as alone, the whole
  schedule drawn first (:func:`~federated.model.gp.training.minibatch_schedule`, equal to the
  step-by-step draws);
- the parameters are stacked, one (V, ·) tensor per name; a step builds the (V, b, b)
  kernels in one batched product (the kernel's ``batched_matrix``), factors each in place and
  takes the scaled NLL of every vehicle (:func:`federated.model.gp.gaussian_process.scaled_nll`)
  with its gradient in closed form (below: the kernel's ``batched_gradient``, the mean's
  ``batched_residual`` and ``batched_gradient``, :mod:`federated.model.gp.kernels`,
  :mod:`federated.model.gp.means`);
- the optimiser (Adam or SGD, created fresh at every call) steps the stacked tensors: both
  are elementwise, so one step of the stack is each vehicle's own step;
- after every step the parameters are projected onto the model's ``train_box()``; a
  non-finite loss raises ``FloatingPointError`` and a kernel that is not positive-definite
  ``torch.linalg.LinAlgError``, both naming the vehicle.

Vehicles are grouped by structure (input dimension, mean, kernel) and batch size
b = min(batch_size, n), so every group is exact (no padding). A model joins if it is
:func:`batchable`: a GP of ``model.spec`` whose loss is the scaled NLL of
``model.nll_targets(z, t)`` (the plain GP: t; the calibrated-prior GP: t − m_v(z)) and whose
kernel and mean give the batched pieces; any other model (another kind, a user's kernel or mean
without them) is trained alone by :func:`~federated.model.gp.training.sgd_steps`, through autograd.

Gradient, with K = C + (σ_ε² + jitter) I = L Lᵀ, r = t − m(Z), α = K⁻¹r, W = K⁻¹ − ααᵀ,
M = W ∘ C, a = z / l (scaled inputs) and L(θ) the scaled NLL of b points:

    ∂L/∂log σ_o = Σ_ij M_ij / b                                                   (RBF kernel)
    ∂L/∂log l_d = ½ Σ_ij M_ij (a_id − a_jd)² / b = (Σ_i a_id² Σ_j M_ij − Σ_ij a_id M_ij a_jd) / b
    ∂L/∂log σ_ε = σ_ε² tr W / b                                                   (the likelihood: here)
    ∂L/∂w       = −[Σ_i α_i, Zᵀα] / b                                             (linear mean w₀ + wᵀz)

Closed form against autograd through the same batched ops, b = 128, d = 4, per vehicle
and step on this machine (2 shared cores, one thread; one 128 × 128 Cholesky 0.17 ms):
V = 1: autograd 2.46 ms, closed form 0.99 ms; V = 10: 1.92 / 0.70 ms; V = 100: 3.19 /
1.86 ms, both written naively (a fresh (V, b, b) tensor per op). The closed form is kept:
its work is one Cholesky, one inverse from it and a few passes over b × b, where
autograd's Cholesky backward alone costs two b × b triangular solves, so ~2 × one
Cholesky is the floor of this gradient. Written in place with torch's batched
``cholesky_ex`` and ``cholesky_inverse`` a vehicle-step measured 3.5-3.8 × one Cholesky at
V = 100; with LAPACK in place (:class:`Workspace`) 2.4 × at V = 100 and 2.5 × at V = 10
in the same run (4.4 × against 5.4 × at V = 1), against 19 × one vehicle at a time
through autograd (``benchmarks/bench_training.py``).
"""
from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
import torch
from scipy.linalg import blas, lapack

from federated.model.gp.gaussian_process import DTYPE, JITTER, GPSpec, conditioning_indices
from federated.model.gp.kernels import Kernel
from federated.model.gp.means import Mean
from federated.model.gp.optimizer import optimizer
from federated.model.gp.training import SGDSettings, evaluation_loss, minibatch_schedule, sgd_steps, single_threaded

LOG_2PI = math.log(2.0 * math.pi)
GATHER = 32  # steps whose minibatches are gathered at once (memory: GATHER · V · b · d floats)
CHUNK = 64  # vehicles whose b × b buffers a step works through at a time (cache-sized; see Workspace)


BATCHED_PIECES = (("kernel", "batched_matrix"), ("kernel", "batched_gradient"), ("mean", "batched_residual"),
                  ("mean", "batched_gradient"))  # what a model's kernel and mean give the closed-form steps


def batchable(model) -> bool:
    """Whether :func:`sgd_steps_batched` can train ``model``: a GP of ``model.spec`` whose loss is
    ``scaled_nll(params, z, model.nll_targets(z, t), model.mean, model.kernel)``, its kernel and mean
    with the batched pieces (:data:`BATCHED_PIECES`)."""
    return (isinstance(getattr(model, "spec", None), GPSpec) and callable(getattr(model, "nll_targets", None))
            and all(callable(getattr(getattr(model, part, None), name, None)) for part, name in BATCHED_PIECES))


class Workspace:
    """Buffers for the scaled NLL of V vehicles' b-point batches, d inputs, reused at every step.

    A fresh (V, b, b) tensor per operation costs more than the arithmetic (page faults on
    every new allocation: 1.86 ms a vehicle-step at V = 100 against 0.70 ms at V = 10,
    measured), so the kernel C is built in one reused buffer and K = C + σ²I in a second,
    where LAPACK factors and inverts it in place (``scipy.linalg.lapack``: dpotrf, dpotrs,
    dpotri, then one dsymm for M·[a, 1]). Written by hand, not through torch's wrappers:
    ``cholesky_ex`` and ``cholesky_inverse`` return fresh tensors and zero the other
    triangle (a ``tril`` and a copy each: a quarter of the step), while the in-place calls
    of one vehicle cost 0.20 ms against 0.27-0.41 ms (b = 128, one thread). The calls run
    one vehicle at a time (~5 µs of Python each, against ~0.1 ms of work) with one BLAS
    thread (:func:`~federated.model.gp.training.single_threaded`). Vehicles are taken
    ``CHUNK`` at a time, so the buffers are at most 2 · CHUNK · b² floats.

    Layout: K[v] is C-ordered and symmetric, so its transpose is the same matrix in the
    Fortran order LAPACK reads; its "lower" triangle there is K[v]'s upper one. After the
    factor and the inverse, K[v]'s upper triangle (diagonal included) holds K⁻¹ and its
    strict lower one is untouched.
    """

    def __init__(self, vehicles: int, b: int, d: int, mean: Mean, kernel: Kernel, chunk: int = CHUNK):
        self.b, self.d, self.chunk = b, d, min(chunk, vehicles)
        self.mean, self.kernel = mean, kernel
        self.C = torch.empty(self.chunk, b, b, dtype=DTYPE)
        self.K = torch.empty(self.chunk, b, b, dtype=DTYPE)

    def loss_and_grad(self, params: dict[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor, grad: bool = True):
        """Scaled NLL (V,) of every vehicle's batch ``z`` (V, b, d), ``t`` (V, b) and, if ``grad``,
        its gradient {name: (V, ·)}. Raises ``torch.linalg.LinAlgError`` naming the (0-based)
        vehicle whose kernel is not positive-definite (``bad_vehicle`` attribute)."""
        V = z.shape[0]
        loss = torch.empty(V, dtype=DTYPE)
        grads = {k: torch.empty_like(v) for k, v in params.items()} if grad else {}
        for lo in range(0, V, self.chunk):
            hi = min(V, lo + self.chunk)
            part = {k: v[lo:hi] for k, v in params.items()}
            out = self._chunk(part, z[lo:hi], t[lo:hi], grad, lo)
            loss[lo:hi] = out[0]
            for k in grads:
                grads[k][lo:hi] = out[1][k]
        return loss, grads

    def _chunk(self, p: dict[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor, grad: bool, first: int):
        V, b, _ = z.shape
        C, K = self.C[:V], self.K[:V]
        saved = self.kernel.batched_matrix(p, z, C)  # the kernels C (V, b, b)
        noise = torch.exp(2.0 * p["log_sigma_eps"])  # (V, 1) σ_ε²
        K.copy_(C)
        K.diagonal(dim1=1, dim2=2).add_(noise + JITTER)
        r = self.mean.batched_residual(p, z, t)  # t − m(z) (V, b)
        k_np, r_np = K.numpy(), np.ascontiguousarray(r.numpy())
        alpha_np, info = np.empty((V, b)), np.zeros(V, dtype=np.int64)
        for v in range(V):  # K = L Lᵀ in place, α = K⁻¹r
            factor, info[v] = lapack.dpotrf(k_np[v].T, lower=1, overwrite_a=1, clean=0)
            alpha_np[v] = lapack.dpotrs(factor, r_np[v], lower=1)[0]
        factor_diag = K.diagonal(dim1=1, dim2=2)
        # OpenBLAS factors a NaN kernel without complaint: a NaN reaches the factor's diagonal
        # at or after its row, so a non-finite diagonal fails as a failed minor does
        broken = np.flatnonzero((info != 0) | ~torch.isfinite(factor_diag).all(1).numpy())
        if broken.size:
            v = int(broken[0])
            order = int(info[v]) if info[v] != 0 else int(torch.nonzero(~torch.isfinite(factor_diag[v]))[0, 0]) + 1
            error = torch.linalg.LinAlgError(
                f"the kernel matrix is not positive-definite (leading minor of order {order})")
            error.bad_vehicle = first + v
            raise error
        alpha = torch.from_numpy(alpha_np)  # (V, b)
        quad = (r * alpha).sum(1)
        logdet_half = torch.log(factor_diag).sum(1)
        loss = (0.5 * quad + logdet_half + 0.5 * b * LOG_2PI) / b
        if not grad:
            return loss, {}
        for v in range(V):  # K⁻¹ in place of the factor
            lapack.dpotri(k_np[v].T, lower=1, overwrite_c=1)
        K.addcmul_(alpha[:, :, None], alpha[:, None, :], value=-1.0)  # W = K⁻¹ − ααᵀ (upper triangle)
        trace_w = K.diagonal(dim1=1, dim2=2).sum(1)
        g = self.kernel.batched_gradient(p, saved, C, K, symmetric_product)
        g["log_sigma_eps"] = noise * trace_w[:, None] / b
        g.update(self.mean.batched_gradient(alpha, z))
        return loss, g


def symmetric_product(S: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """S[v]·X[v] (V, b, k) for V symmetric matrices S (V, b, b) held in their upper triangle (the
    :class:`Workspace` layout: the lower one in the Fortran order BLAS reads), one dsymm each."""
    V, b, k = X.shape
    s_np = S.numpy()
    rhs = X.transpose(1, 2).contiguous().numpy()  # (V, k, b)
    out = np.empty((V, k, b))
    for v in range(V):
        out[v] = blas.dsymm(1.0, s_np[v].T, rhs[v].T, side=0, lower=1).T
    return torch.from_numpy(out).transpose(1, 2)


def _groups(models: Sequence, sizes: Sequence[int], batch_size: int) -> dict[tuple, list[int]]:
    """{(input_dim, mean, kernel, b): [model positions]}: the models one computation can hold; a model
    that is not :func:`batchable` is a group of its own, ``("alone", position)``."""
    groups: dict[tuple, list[int]] = {}
    for i, (model, n) in enumerate(zip(models, sizes)):
        key = (model.spec.input_dim, model.mean, model.kernel, min(batch_size, n)) if batchable(model) \
            else ("alone", i)
        groups.setdefault(key, []).append(i)
    return groups


def _name(names: Sequence[str] | None, i: int) -> str:
    return f"vehicle {names[i]}" if names is not None else f"model {i}"


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=DTYPE)


def _targets(model, z: np.ndarray, t: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    zt, tt = _tensor(z), _tensor(t)
    return zt, model.nll_targets(zt, tt)


def _gather(models, data, rows: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Every vehicle's minibatch rows (k, b) of its own (z, t) as (k, V, b, d) inputs and (k, V, b)
    targets (``nll_targets`` of the rows, as the one-model loss takes them)."""
    zs, ts = [], []
    for model, (zt, tt), idx in zip(models, data, rows):
        k, b = idx.shape
        z = zt[idx.reshape(-1)]
        zs.append(z.reshape(k, b, -1))
        ts.append(model.nll_targets(z, tt[idx.reshape(-1)]).reshape(k, b))
    return torch.stack(zs, 1), torch.stack(ts, 1)


@single_threaded()
def sgd_steps_batched(
    models: Sequence,
    zs: Sequence[np.ndarray],
    ts: Sequence[np.ndarray],
    steps: int,
    settings: SGDSettings,
    seeds: Sequence[int],
    anchors: Sequence[dict[str, np.ndarray]] | None = None,
    omega: float = 0.0,
    names: Sequence[str] | None = None,
) -> list[list[float]]:
    """:func:`~federated.model.gp.training.sgd_steps` of every model on its own data, as one computation.

    ``models[i]`` trains on ``zs[i]`` (n_i, d), ``ts[i]`` (n_i,) with minibatch seed
    ``seeds[i]`` (and anchor ``anchors[i]``, if given, with weight ``omega``); every model is
    updated. Returns each model's minibatch losses (the data term). Errors name
    ``names[i]`` (else the position); on an error no model is updated.
    """
    V = len(models)
    if not (len(zs) == len(ts) == len(seeds) == V) or (anchors is not None and len(anchors) != V):
        raise ValueError("sgd_steps_batched needs one z, t, seed (and anchor) per model")
    if settings.optimizer not in ("adam", "sgd"):
        raise ValueError(f"unknown optimizer {settings.optimizer!r}")
    sizes = [len(t) for t in ts]
    for i, n in enumerate(sizes):
        if n == 0:
            raise ValueError(f"{_name(names, i)}: no training data")
    results: list = [None] * V
    for key, members in _groups(models, sizes, settings.batch_size).items():
        if key[0] == "alone":  # another kind of model: its own loss, through autograd
            i = members[0]
            alone = copy.deepcopy(models[i])
            try:
                losses = sgd_steps(alone, zs[i], ts[i], steps, settings, seeds[i],
                                   anchor=None if anchors is None else anchors[i], omega=omega)
            except FloatingPointError as exc:
                raise FloatingPointError(f"{_name(names, i)}: {exc}") from None
            results[i] = (alone.get_shared(), losses)
            continue
        trained, losses = _train_group([models[i] for i in members], [zs[i] for i in members], [ts[i] for i in members],
                                       steps, settings, [seeds[i] for i in members],
                                       None if anchors is None else [anchors[i] for i in members], omega,
                                       [_name(names, i) for i in members], key)
        for j, i in enumerate(members):
            results[i] = (trained[j], losses[j])
    for model, (params, _) in zip(models, results):
        model.set_shared(params)
    return [losses for _, losses in results]


def _train_group(models, zs, ts, steps, settings, seeds, anchors, omega, labels, key):
    """One group's steps: ([{name: array}], [[loss]]) per member; ``key`` the group's (d, mean, kernel, b)."""
    d, mean, kernel, b = key
    V = len(models)
    data = [(_tensor(z), _tensor(t)) for z, t in zip(zs, ts)]  # the vehicles' own arrays, not copied
    schedules = [minibatch_schedule(len(tt), b, steps, torch.Generator().manual_seed(seed))
                 for (_, tt), seed in zip(data, seeds)]
    start = [m.get_shared() for m in models]
    params = {k: torch.tensor(np.stack([s[k] for s in start]), dtype=DTYPE) for k in start[0]}
    anchor_t = None
    if anchors is not None and omega > 0.0:
        anchor_t = {k: torch.tensor(np.stack([np.asarray(a[k], dtype=np.float64) for a in anchors]), dtype=DTYPE)
                    for k in params}
    leaves = [params[k] for k in sorted(params)]
    opt = optimizer(settings.optimizer, leaves, settings.lr)
    box = models[0].train_box()
    work = Workspace(V, b, d, mean, kernel)
    losses = torch.empty(steps, V, dtype=DTYPE)
    with torch.no_grad():
        for s in range(steps):
            if s % GATHER == 0:  # the next block's minibatches of every vehicle, (steps, V, b, ·)
                block = _gather(models, data, [sch[s:s + GATHER] for sch in schedules])
            zb, tb = block[0][s % GATHER], block[1][s % GATHER]
            try:
                data_loss, grads = work.loss_and_grad(params, zb, tb)
            except torch.linalg.LinAlgError as exc:
                raise torch.linalg.LinAlgError(f"{labels[exc.bad_vehicle]}: step {s}: {exc}") from None
            total = data_loss
            if anchor_t is not None:
                total = data_loss + omega * sum(((params[k] - anchor_t[k]) ** 2).sum(1) for k in params)
                for k in params:
                    grads[k] += 2.0 * omega * (params[k] - anchor_t[k])
            finite = torch.isfinite(total)
            if not bool(finite.all()):
                v = int(torch.nonzero(~finite)[0, 0])
                raise FloatingPointError(f"{labels[v]}: non-finite training loss {float(total[v])} at step {s}")
            for k in params:
                params[k].grad = grads[k]
            opt.step()
            for k, (lo, hi) in box.items():  # projected step: stay inside the model's training box
                params[k].clamp_(lo, hi)
            losses[s] = data_loss
    trained = [{k: params[k][i].numpy().copy() for k in params} for i in range(V)]
    return trained, losses.T.tolist()


@single_threaded()
def evaluation_losses(models: Sequence, zs: Sequence[np.ndarray], ts: Sequence[np.ndarray], cap: int,
                      names: Sequence[str] | None = None) -> list[float]:
    """:func:`~federated.model.gp.training.evaluation_loss` of every model, batched: the loss at the
    model's parameters on its fixed, evenly spaced subset of ≤ ``cap`` points (errors name ``names[i]``)."""
    subsets = [conditioning_indices(len(t), cap) for t in ts]
    out: list[float] = [math.nan] * len(models)
    for key, members in _groups(models, [len(i) for i in subsets], cap).items():
        if key[0] == "alone":
            out[members[0]] = evaluation_loss(models[members[0]], np.asarray(zs[members[0]]), np.asarray(ts[members[0]]), cap)
            continue
        d, mean, kernel, m = key
        data = [_targets(models[i], np.asarray(zs[i])[subsets[i]], np.asarray(ts[i])[subsets[i]]) for i in members]
        shared = [models[i].get_shared() for i in members]
        params = {k: torch.tensor(np.stack([s[k] for s in shared]), dtype=DTYPE) for k in shared[0]}
        try:
            with torch.no_grad():
                loss, _ = Workspace(len(members), m, d, mean, kernel).loss_and_grad(
                    params, torch.stack([zt for zt, _ in data]), torch.stack([tt for _, tt in data]), grad=False)
        except torch.linalg.LinAlgError as exc:
            raise torch.linalg.LinAlgError(f"{_name(names, members[exc.bad_vehicle])}: evaluation loss: {exc}") from None
        for j, i in enumerate(members):
            out[i] = float(loss[j])
    return out
