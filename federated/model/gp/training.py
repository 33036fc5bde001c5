"""Algorithm 2: minibatch stochastic-gradient steps on a vehicle's own data.

Each step samples a minibatch of ``b`` points without replacement (torch generator
seeded by the caller → deterministic), evaluates the model loss on it (scaled NLL, cost
O(b³)) and takes one optimiser step on the shared parameters. The optimiser is Adam by
default (the SGD variant the paper cites) or plain SGD (Eq. 3); it is created fresh at
every call, i.e. at the start of every round, as a stateless federated client does.

With an ``anchor`` θ̂ and ``omega`` ω the loss becomes the personalization objective
(Eq. 8 with the sign corrected, as in Ditto, Li et al. 2021):

    min_θ  L(θ) + ω ‖θ − θ̂‖²₂

The paper prints ``− ω‖θ̂ − θ‖²``, which would reward moving away from θ̂ and is
unbounded below; the text ("encourages a solution close to θ̂") describes the ``+``.
The norm runs over every shared parameter, in the space they are stored and averaged in.
"""
from __future__ import annotations

import zlib
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import scipy.linalg  # noqa: F401  (its OpenBLAS loaded before the thread limit below looks for BLAS libraries)
import torch
from threadpoolctl import ThreadpoolController

from federated.model.gp.gaussian_process import DTYPE, conditioning_indices
from federated.model.gp.optimizer import optimizer
from federated.model.gp.sgd_settings import SGDSettings  # noqa: F401  (where it has always been imported from)


_BLAS: ThreadpoolController | None = None  # numpy's and scipy's OpenBLAS, found once (a lookup costs ~1.6 ms)


@contextmanager
def single_threaded() -> Iterator[None]:
    """Run torch and the BLAS of numpy and scipy single-threaded inside the block, then restore them.

    Minibatch GP steps work on b ≤ 256 matrices, where intra-op threads only add
    synchronisation: measured here on the shared 2-core machine, 150 steps at b = 64 took
    12-17 ms a step with 1 thread and 64-75 ms with 2; the per-vehicle LAPACK calls of
    :mod:`~federated.model.gp.batched_training` took 0.20 ms with one OpenBLAS thread and
    0.75-2.5 ms with two on busy cores.
    """
    global _BLAS
    if _BLAS is None:
        _BLAS = ThreadpoolController()
    previous = torch.get_num_threads()
    if previous != 1:
        torch.set_num_threads(1)
    try:
        with _BLAS.limit(limits=1, user_api="blas"):
            yield
    finally:
        if previous != 1:
            torch.set_num_threads(previous)


RANDPERM_MAX = 8192  # below this a full permutation is cheaper than rejection sampling


def minibatch_indices(n: int, b: int, gen: torch.Generator) -> torch.Tensor:
    """``b`` distinct indices drawn uniformly from ``range(n)`` (all of them if b ≥ n).

    Small n: the first b of a random permutation. Large n: uniform draws with duplicates
    rejected in order of first occurrence (the sequential definition of sampling without
    replacement), O(b) instead of the O(n) permutation that would dominate a step on a
    pooled 10⁶-point dataset.
    """
    if b >= n:
        return torch.arange(n)
    if n <= RANDPERM_MAX:
        return torch.randperm(n, generator=gen)[:b]
    chosen = np.empty(0, dtype=np.int64)
    while chosen.size < b:
        draws = np.concatenate([chosen, torch.randint(n, (2 * b,), generator=gen).numpy()])
        _, first = np.unique(draws, return_index=True)
        chosen = draws[np.sort(first)]
    return torch.from_numpy(chosen[:b].copy())


def minibatch_schedule(n: int, b: int, steps: int, gen: torch.Generator) -> torch.Tensor:
    """The indices (steps, b) of ``steps`` successive :func:`minibatch_indices` calls on ``gen``, drawn at once.

    Row s equals the s-th call's draw (tests/test_batched_training.py), so a training run
    that fixes its whole schedule first draws the same minibatches as one that draws them
    step by step. Large n: the per-step uniform draws come from one ``torch.randint`` of
    steps·2b values (torch's CPU generator fills a tensor serially, so one call of k·m values
    equals k calls of m) and the first occurrences of each row are found by one stable sort;
    a row with fewer than b distinct draws (rare: b close to n) continues the stream as
    :func:`minibatch_indices` does, from that row on. Measured at n = 10⁴, b = 128: 87 µs a
    step drawn one by one, ~4 µs in a schedule of 20.
    """
    if b >= n:
        return torch.arange(n).expand(steps, n).clone()
    if n <= RANDPERM_MAX:
        return torch.stack([torch.randperm(n, generator=gen)[:b] for _ in range(steps)]) if steps else \
            torch.empty(0, b, dtype=torch.int64)
    draws = torch.randint(n, (steps, 2 * b), generator=gen).numpy()
    order = np.argsort(draws, axis=1, kind="stable")
    ranked = np.take_along_axis(draws, order, 1)
    first_ranked = np.ones(draws.shape, dtype=bool)
    first_ranked[:, 1:] = ranked[:, 1:] != ranked[:, :-1]  # stable: the earliest of equal draws ranks first
    first = np.empty_like(first_ranked)
    np.put_along_axis(first, order, first_ranked, 1)
    short = np.flatnonzero(first.sum(1) < b)
    done = steps if short.size == 0 else int(short[0])
    positions = np.argsort(~first[:done], axis=1, kind="stable")[:, :b]  # the first b first occurrences, in order
    rows = [np.take_along_axis(draws[:done], positions, 1)]
    stream = list(draws[done:])  # the rest of the stream, in chunks of 2b, continued sequentially
    for _ in range(done, steps):
        chosen = np.empty(0, dtype=np.int64)
        while chosen.size < b:
            chunk = stream.pop(0) if stream else torch.randint(n, (2 * b,), generator=gen).numpy()
            merged = np.concatenate([chosen, chunk])
            _, firsts = np.unique(merged, return_index=True)
            chosen = merged[np.sort(firsts)]
        rows.append(chosen[None, :b])
    return torch.from_numpy(np.ascontiguousarray(np.concatenate(rows)))


def stream_seed(seed: int, vehicle: str, round_index: int, phase: str) -> int:
    """A 63-bit seed for one (vehicle, round, phase) minibatch stream, independent of run order."""
    ss = np.random.SeedSequence([seed, zlib.crc32(vehicle.encode()), round_index, zlib.crc32(phase.encode())])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


@single_threaded()  # a contextmanager is also a decorator: every call runs single-threaded
def sgd_steps(
    model,
    z: np.ndarray,
    t: np.ndarray,
    steps: int,
    settings: SGDSettings,
    seed: int,
    anchor: dict[str, np.ndarray] | None = None,
    omega: float = 0.0,
) -> list[float]:
    """Run ``steps`` minibatch steps from the model's current parameters; update the model.

    ``z`` (n, d) and ``t`` (n,) are standardised data. Returns the minibatch losses (the
    data term, without the penalty). After every step the parameters are projected onto the
    model's ``train_box()`` (projected SGD). Raises ``FloatingPointError`` on a non-finite
    loss. Runs single-threaded (:func:`single_threaded`).
    """
    n = len(t)
    if n == 0:
        raise ValueError("no training data")
    zt = torch.as_tensor(np.asarray(z, dtype=np.float64), dtype=DTYPE)
    tt = torch.as_tensor(np.asarray(t, dtype=np.float64), dtype=DTYPE)
    params = {k: torch.tensor(v, dtype=DTYPE, requires_grad=True) for k, v in model.get_shared().items()}
    anchor_t = None if anchor is None else {k: torch.as_tensor(anchor[k], dtype=DTYPE) for k in params}
    leaves = [params[k] for k in sorted(params)]
    opt = optimizer(settings.optimizer, leaves, settings.lr)
    box = model.train_box()
    b = min(settings.batch_size, n)
    schedule = minibatch_schedule(n, b, steps, torch.Generator().manual_seed(seed))
    losses: list[float] = []
    for idx in schedule:
        opt.zero_grad()
        data_loss = model.loss(params, zt[idx], tt[idx])
        loss = data_loss
        if anchor_t is not None and omega > 0.0:
            loss = loss + omega * sum(((params[k] - anchor_t[k]) ** 2).sum() for k in params)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite training loss {float(loss)}")
        loss.backward()
        opt.step()
        with torch.no_grad():  # projected step: stay inside the model's training box
            for k, (lo, hi) in box.items():
                params[k].clamp_(lo, hi)
        losses.append(float(data_loss.detach()))
    model.set_shared({k: v.detach().numpy().copy() for k, v in params.items()})
    return losses


def evaluation_loss(model, z: np.ndarray, t: np.ndarray, cap: int) -> float:
    """Loss at the model's parameters on a fixed, evenly spaced subset of ≤ ``cap`` points."""
    idx = conditioning_indices(len(t), cap)
    params = {k: torch.as_tensor(v, dtype=DTYPE) for k, v in model.get_shared().items()}
    with torch.no_grad(), single_threaded():
        return float(model.loss(params, torch.as_tensor(z[idx], dtype=DTYPE), torch.as_tensor(t[idx], dtype=DTYPE)))
