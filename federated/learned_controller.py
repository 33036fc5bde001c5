"""A learned driver model as a ``sim.controllers.Controller``: the model drives in SUMO.

The engine calls :meth:`LearnedController.command` once per step with the state of all
followers the controller drives; their features are stacked into one ``(n, d)`` matrix
and the model predicts for all of them in one call. ``sim`` never imports this module:
the replay hands an instance to the engine like any other controller.

Presets (:mod:`federated.features`):

- ``dynamic`` (target ``next_accel``): the model predicts the acceleration â over the
  coming step from the state at its start (gap, Δv, v, leader acceleration, ...), the
  same pairing as its training rows (y[k] = (v[k+1] − v[k])/dt from the state at k). The
  command is v(t+dt) = max(v + â·dt, 0).
- ``paper`` (target ``speed``): a static map leader speed → own speed, trained on rows
  (v_L[k], v[k]). The command is f(v_L(t+dt)) with v_L(t+dt) = v_L + a_L·dt, the
  leader's speed at the end of the step (its acceleration is held over the step). The
  map ignores the gap, so closed-loop it drifts in gap: the replay reports that.

GP fast path. A GP's posterior mean is m(z) + k(z, Z)·α with α = (K + σ²I)⁻¹(t − m(Z))
fixed once the model is conditioned. At construction the adapter folds the fixed
standardisation z = (x − c)/s and the inverse length scales into one affine map of the
raw features, and the prior mean into raw-feature weights, so a step costs one
(n × M) kernel block in numpy: no per-step dict building, standardising or torch calls.
numpy beats torch at this size (n ≤ 8, M ≤ 512: torch's per-call dispatch overhead
exceeds the arithmetic); ``benchmarks/bench_replay.py`` measures both paths. Models
that are not GPs use their own batched ``predict``.
"""
from __future__ import annotations

import numpy as np

from sim.controllers import FollowerState


def _state_features(state: FollowerState, dt: float, inputs: tuple[str, ...], leader_ahead: bool) -> np.ndarray:
    """Raw feature matrix (n, d) of the followers, columns as named in ``inputs``.

    ``leader_ahead``: use the leader's speed at the end of the step (paper preset).
    """
    leader_speed = state.leader_speed + state.leader_accel * dt if leader_ahead else state.leader_speed
    columns = {
        "gap": state.gap,
        "dv": leader_speed - state.speed,
        "speed": state.speed,
        "leader_speed": leader_speed,
        "leader_accel": state.leader_accel,
        "accel": state.accel,
    }
    unknown = [name for name in inputs if name not in columns]
    if unknown:
        raise ValueError(f"learned controller: model reads feature(s) {unknown} that a follower state does not provide")
    return np.column_stack([np.asarray(columns[name], dtype=np.float64) for name in inputs])


class _AffineGP:
    """Posterior mean of a conditioned GP in raw feature and target units (numpy).

    With z = (x − c)/s and ARD length scales l, a = z/l = x·w − b (w = 1/(s·l), b = c·w)
    and Z the conditioning inputs scaled the same way, the kernel exponent is
    a·Z_j − ½‖Z_j‖² − ½‖a‖² = [x, 1, ‖a‖²] · [w∘Z_j, −b·Z_j − ½‖Z_j‖², −½]: one matrix
    product of an (n, d+2) by a precomputed (d+2, M) matrix, then one exp and one
    mat-vec with α. Output y = t_c + t_s·(m(z) + σ_o² k·α), m(z) = w₀ + Σ w_d z_d, with
    t_s·σ_o² folded into α and the mean folded into raw-feature weights.
    """

    def __init__(self, model):
        features = model.features
        predictor = model.predictor()  # holds α = (K + σ²I)⁻¹(t − m(Z)) and Z/l, computed once
        centers = np.asarray(features.centers, dtype=np.float64)
        scales = np.asarray(features.scales, dtype=np.float64)
        self.w = predictor.inv_l / scales
        self.b = centers * self.w
        cond = predictor.cond_scaled  # (M, d), Z/l
        self.dim = cond.shape[1]
        self.basis = np.vstack([
            self.w[:, None] * cond.T,
            (-(cond @ self.b) - 0.5 * predictor.cond_sq)[None, :],
            np.full((1, cond.shape[0]), -0.5),
        ])
        self.alpha = predictor.alpha * predictor.var_o * features.target_scale
        self.out_offset = float(features.target_center)
        if predictor.weights is not None:
            mean_w = predictor.weights[1:] / scales
            self.out_offset += features.target_scale * (predictor.weights[0] - float(centers @ mean_w))
            self.mean_w = mean_w * features.target_scale
        else:
            self.mean_w = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        a = x * self.w - self.b
        aug = np.empty((x.shape[0], self.dim + 2))
        aug[:, : self.dim] = x
        aug[:, self.dim] = 1.0
        aug[:, self.dim + 1] = (a * a).sum(axis=1)
        exponent = aug @ self.basis
        np.minimum(exponent, 0.0, out=exponent)  # −½‖a − Z_j‖² ≤ 0; clamps round-off
        np.exp(exponent, out=exponent)
        y = exponent @ self.alpha + self.out_offset
        if self.mean_w is not None:
            y += x @ self.mean_w
        return y


class LearnedController:
    """Drives followers with a learned model (see the module docstring).

    ``model``: a driver model (:mod:`federated.models` interface: ``features`` and a
    batched ``predict(x_raw)``). ``fast``: use the folded GP path when the model is a GP.
    After each ``command``, ``accel`` holds the acceleration over that step (m/s²).
    """

    def __init__(self, model, fast: bool = True):
        self.model = model
        self.features = model.features
        self.dynamic = bool(self.features.dynamic)
        if not self.dynamic and self.features.target != "speed":
            raise ValueError(f"learned controller: cannot drive with target {self.features.target!r}")
        self._predict = _AffineGP(model) if fast and hasattr(model, "predictor") else model.predict
        self.accel: np.ndarray = np.zeros(0)

    def reset(self, state: FollowerState) -> None:
        self.accel = np.asarray(state.accel, dtype=np.float64).copy()

    def predict(self, state: FollowerState, dt: float) -> np.ndarray:
        """The model's raw prediction for every follower: â (m/s²) or v(t+dt) (m/s)."""
        x = _state_features(state, dt, self.features.inputs, leader_ahead=not self.dynamic)
        return np.asarray(self._predict(x), dtype=np.float64)

    def command(self, state: FollowerState, dt: float) -> np.ndarray:
        prediction = self.predict(state, dt)
        speed = np.asarray(state.speed, dtype=np.float64)
        if self.dynamic:
            new_speed = np.maximum(speed + prediction * dt, 0.0)
        else:
            new_speed = np.maximum(prediction, 0.0)
        self.accel = (new_speed - speed) / dt
        return new_speed
