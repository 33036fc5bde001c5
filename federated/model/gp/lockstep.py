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

from federated.model.features import inputs_from_state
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
        self._groups: list[tuple] = []
        self._groups_key: tuple | None = None  # the predictors _groups was made for

    def _stack(self, group: tuple[int, ...], gps: list) -> GPStack:
        stack = self._stacks.get(group)
        if stack is None or any(a is not b for a, b in zip(stack.predictors, gps)):
            stack = self._stacks[group] = GPStack(gps)
        return stack

    def predict(self, x_raw: np.ndarray) -> np.ndarray:
        """Mean of every row (physical units), block i (n = rows / P consecutive rows) from member i.

        A member with ``mean_from_gp`` (:class:`~federated.model.kinds.gp_driver.GPDriverModel`)
        has its GP's posterior mean taken in one :meth:`GPStack.means` with the members of its
        conditioning-set shape; any other gives its ``predict_dist`` mean. Each GP member's block is
        bit-identical to its own ``predict``."""
        x = self._rows(x_raw)
        return self._means(x, lambda i: self.members[i].predict_dist(x[i], noise=False)[0])

    def accel_command(self, **state: np.ndarray) -> np.ndarray:
        """Every member's acceleration (m/s²) over the next step, block i of the state arrays from member i,
        each equal to the member's own ``accel_command`` on its block (a mean rollout of all of them at
        once: :func:`federated.model.evaluation.recorded_scoring.batched_rollout`)."""
        x = self._rows(inputs_from_state(self.features, **state))
        n = x.shape[1]
        return self._means(x, lambda i: self.members[i].accel_command(
            **{k: np.asarray(v)[i * n:(i + 1) * n] for k, v in state.items()}))

    def _means(self, x: np.ndarray, other) -> np.ndarray:
        """Each block's mean from the blocks ``x`` (P, n, d): GP members by conditioning-set shape,
        standardised, evaluated and put back in physical units as stacked arrays (each member's own
        elementwise steps); ``other(i)`` for the rest."""
        out = np.empty(x.shape[:2])
        done = np.zeros(len(self.members), dtype=bool)
        for idx, stack, centers, scales, t_scale, t_center, fixed in self._mean_groups():
            z = (x[idx] - centers) / scales  # FeatureSpec.standardize_x of each block
            r = stack.means(z) if len(idx) > 1 else stack.predictors[0](z[0])[None]
            for j in fixed:
                r[j] = self.members[idx[j]].mean_from_gp(z[j], r[j])
            out[idx] = r * t_scale + t_center  # FeatureSpec.unstandardize_y
            done[idx] = True
        for i in np.flatnonzero(~done):
            out[i] = other(i)
        return out.reshape(-1)

    def _mean_groups(self) -> list[tuple]:
        """(members, their GPStack, stacked x centres and scales (P, 1, d), target scales and centres (P, 1),
        the positions in the group of the members whose prediction is not the GP's posterior mean itself:
        a fixed mean, :meth:`~federated.model.gp.means.FixedMean.predictive_mean`) per conditioning-set shape
        of the GP members, made once per set of predictors."""
        gps = {i: m.predictor() for i, m in enumerate(self.members) if hasattr(m, "mean_from_gp")}
        key = tuple(id(gp) for gp in gps.values())
        if self._groups_key != key:
            groups = []
            for idx in _by_shape(gps).values():
                feats = [self.members[i].features for i in idx]
                centers = np.stack([np.broadcast_to(np.asarray(f.centers), (f.dim,)) for f in feats])[:, None, :]
                scales = np.stack([np.broadcast_to(np.asarray(f.scales), (f.dim,)) for f in feats])[:, None, :]
                fixed = [j for j, i in enumerate(idx) if not self.members[i].prior.identity]
                groups.append((idx, self._stack(tuple(idx), [gps[i] for i in idx]), centers, scales,
                               np.array([[f.target_scale] for f in feats]), np.array([[f.target_center] for f in feats]),
                               fixed))
            self._groups, self._groups_key = groups, key
        return self._groups

    def _rows(self, x_raw: np.ndarray) -> np.ndarray:
        """The rows as blocks (P, n, d), block i member i's."""
        x = np.atleast_2d(x_raw)
        P = len(self.members)
        if x.shape[0] % P:
            raise ValueError(f"Lockstep of {P} members needs a multiple of {P} rows, got {x.shape[0]}")
        return x.reshape(P, x.shape[0] // P, x.shape[1])

    def predict_dist(self, x_raw: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(mean, variance) of every row, block i (n = rows / P consecutive rows) from member i."""
        blocks = self._rows(x_raw)
        parts = [m.dist_inputs(b) if hasattr(m, "dist_inputs") else None for m, b in zip(self.members, blocks)]
        gp_out: dict[int, tuple] = {}
        groups = _by_shape({i: part[1] for i, part in enumerate(parts) if part is not None and part[1] is not None})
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


def _by_shape(gps: dict[int, object]) -> dict[tuple, list[int]]:
    """Member index → GP predictor, grouped by the predictor's conditioning-set shape (first-seen order):
    the predictors that can run as one GPStack."""
    groups: dict[tuple, list[int]] = {}
    for i, gp in gps.items():
        groups.setdefault(gp.cross.shape, []).append(i)
    return groups
