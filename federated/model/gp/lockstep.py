"""Several Gaussian predictors stepped side by side, as one predictor of stacked rows.

A sampled rollout (:mod:`federated.model.evaluation.sampled_rollout`) calls ``predict_dist`` once a
step on a few dozen rows, and every method of a car rolls out along the same recorded
leader. :class:`Lockstep` lets all of them share each step: rows ``[i·n, (i+1)·n)`` of a
call are member i's, and the GP halves of the members whose conditioning sets have one
shape run as one :class:`~federated.model.gp.gaussian_process.GPStack` (one batched kernel, triangular solve
and variance reduction instead of one per member). A member is any Gaussian predictor
(``features``, ``predict_dist``); one that also splits its predictive into
``dist_inputs(x) -> (z, GPPredictor | None)`` and ``dist_from_gp(z, (mean, latent var) |
None, noise)`` (:class:`~federated.model.kinds.gp_driver.GPDriverModel`, whatever its prior mean) joins a stack; any other (a
calibrated law, a :class:`~federated.model.kinds.residual_gaussian.ResidualGaussian`) is called
on its block alone. Each member's (mean, variance) is bit-identical to its own
``predict_dist`` of its block (tests/test_lockstep.py).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from federated.model.gp.gaussian_process import GPStack


class Lockstep:
    """P Gaussian predictors as one: ``predict_dist`` of (P·n, d) rows, block i by ``members[i]``."""

    def __init__(self, members: Sequence) -> None:
        self.members = list(members)
        if not self.members:
            raise ValueError("Lockstep needs at least one predictor")
        inputs = {tuple(m.features.inputs) for m in self.members}
        if len(inputs) != 1:
            raise ValueError(f"Lockstep members must read the same inputs, got {sorted(inputs)}")
        self.features = self.members[0].features
        self._stacks: dict[tuple[int, ...], GPStack] = {}

    def _stack(self, group: tuple[int, ...], gps: list) -> GPStack:
        stack = self._stacks.get(group)
        if stack is None or any(a is not b for a, b in zip(stack.predictors, gps)):
            stack = self._stacks[group] = GPStack(gps)
        return stack

    def predict_dist(self, x_raw: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(mean, variance) of every row, block i (n = rows / P consecutive rows) from member i."""
        x = np.atleast_2d(x_raw)
        P = len(self.members)
        if x.shape[0] % P:
            raise ValueError(f"Lockstep of {P} members needs a multiple of {P} rows, got {x.shape[0]}")
        blocks = np.split(x, P)
        parts = [m.dist_inputs(b) if hasattr(m, "dist_inputs") else None for m, b in zip(self.members, blocks)]
        gp_out: dict[int, tuple] = {}
        groups: dict[tuple, list[int]] = {}
        for i, part in enumerate(parts):
            if part is not None and part[1] is not None:
                groups.setdefault(part[1].cond_scaled.shape, []).append(i)
        for idx in groups.values():
            if len(idx) > 1:
                gps = [parts[i][1] for i in idx]
                outs = self._stack(tuple(idx), gps).mean_and_variance(np.stack([parts[i][0] for i in idx]), noise=False)
                gp_out.update(zip(idx, outs))
            else:
                gp_out.update((i, parts[i][1].mean_and_variance(parts[i][0], noise=False)) for i in idx)
        means, variances = [], []
        for i, (m, b) in enumerate(zip(self.members, blocks)):
            if parts[i] is None:
                mean, var = m.predict_dist(b, noise)
            else:
                mean, var = m.dist_from_gp(parts[i][0], gp_out.get(i), noise)
            means.append(np.asarray(mean, dtype=np.float64))
            variances.append(np.asarray(var, dtype=np.float64))
        return np.concatenate(means), np.concatenate(variances)
