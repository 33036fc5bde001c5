"""Sampled open-loop rollouts of a Gaussian acceleration model, and their 5-95 % speed band.

The rollout of :mod:`federated.model.evaluation.rollout` with the acceleration *drawn* each step
instead of taken at its mean. S samples run side by side (one batched ``predict_dist``
call of S rows per step), each feeding back its own speed and gap (dt s per step):

    a_k^s   = μ(x_k^s) + σ(x_k^s)·e_k^s,   σ² the predictive variance *with* noise (the
              recorded trace carries process noise too)
    e_0^s   = ξ_0^s,   e_k^s = ρ·e_{k−1}^s + √(1−ρ²)·ξ_k^s,   ξ_k^s ~ N(0, 1) iid (seeded)
    v_{k+1} = max(0, v_k + a_k·dt),   gap_{k+1} = gap_k + dt·((vL_k + vL_{k+1}) − (v_k + v_{k+1}))/2

e is a stationary AR(1) process (:func:`ar1_noise`): each step's draw has the marginal
predictive N(μ, σ²) at its visited state, and ρ only correlates consecutive draws (the
real one-step residual of a law is strongly autocorrelated: a driver is slow or brisk for
seconds, not for one 0.1 s step). ρ = 0 is independent draws, bit-identical to plain
``standard_normal``; a model's ρ is the lag-1 autocorrelation of its one-step residuals on
its own training data (:func:`federated.model.evaluation.uncertainty.residual_autocorrelation`). The
band is the spread of the closed feedback loop under the model's own one-step uncertainty. ``predictor`` is anything with ``features`` (a dynamic
:class:`~federated.model.features.FeatureSpec`) and ``predict_dist(x_raw) -> (mean m/s²,
variance (m/s²)²)``; a GP costs O(S·M²) a step.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from federated.model.features import state_columns
from federated.model.gp.lockstep import Lockstep
from federated.model.evaluation.rollout import feedback_rollout

BAND = (0.05, 0.95)  # quantiles of the sampled speeds that bound the band


def step_inputs(inputs, gap, speed, leader_speed, accel, leader_accel) -> np.ndarray:
    """``features.inputs_from_state`` for one rollout step's float64 rows: raw inputs (n, len(inputs)).

    The same columns (:func:`~federated.model.features.state_columns`), written into one
    array without the per-keyword conversions: a rollout step is a few dozen rows, where
    those fixed costs were a sixth of the step. ``leader_speed``, ``leader_accel`` may be
    scalars (one leader row for every sample).
    """
    cols = state_columns(gap=gap, speed=speed, leader_speed=leader_speed, accel=accel, leader_accel=leader_accel)
    x = np.empty((np.shape(speed)[0], len(inputs)))
    for j, name in enumerate(inputs):
        x[:, j] = cols[name]
    return x


def feedback_loop(predictor, vl: np.ndarray, al: np.ndarray, dt: float, eps: np.ndarray,
                  speed: np.ndarray, gap: np.ndarray, a_prev: np.ndarray) -> None:
    """Fill rows 1..T-1 of ``speed`` and ``gap`` (T, n) from row 0, the draws ``eps`` (T−1, n) fed back.

    ``vl``, ``al``: the leader's speed and acceleration, (T,) (one leader for all n) or (T, n);
    ``a_prev`` (n,) the applied acceleration before row 0. The step of the module docstring,
    the operations in the same order as ever (``speed[k+1]`` written in place; the leader's
    vL_k + vL_{k+1} summed once for all k): every value is bit-identical.
    """
    inputs = predictor.features.inputs

    def drawn(k, gap, speed, leader_speed, accel, leader_accel):  # a_k = μ + σ·e_k at the visited state
        x = step_inputs(inputs, gap=gap, speed=speed, leader_speed=leader_speed, accel=accel, leader_accel=leader_accel)
        mean, var = predictor.predict_dist(x)
        return np.asarray(mean, dtype=np.float64) + np.sqrt(np.asarray(var, dtype=np.float64)) * eps[k]
    feedback_rollout(drawn, vl, al, dt, speed, gap, a_prev)


def ar1_noise(rng: np.random.Generator, steps: int, n: int, rho: float = 0.0) -> np.ndarray:
    """(steps, n) draws of n independent stationary AR(1) processes with unit marginal variance.

    e_0 = ξ_0, e_k = ρ·e_{k−1} + √(1−ρ²)·ξ_k, ξ = ``rng.standard_normal((steps, n))``; ρ in
    [0, 1). ρ = 0 returns ξ itself (the independent draws, bit for bit).
    """
    rho = float(rho)
    if not 0.0 <= rho < 1.0:
        raise ValueError(f"rho must be in [0, 1), got {rho!r}")
    xi = rng.standard_normal((max(int(steps), 0), n))
    if rho == 0.0:
        return xi
    e = np.empty_like(xi)
    c = np.sqrt(1.0 - rho * rho)
    for k in range(xi.shape[0]):
        e[k] = xi[k] if k == 0 else rho * e[k - 1] + c * xi[k]
    return e


@dataclass(frozen=True)
class RolloutBand:
    """Per-row quantiles of S sampled speed traces (m/s, shape (T,)) and the samples (S, T)."""

    low: np.ndarray
    median: np.ndarray
    high: np.ndarray
    speeds: np.ndarray

    def inside(self, speed: np.ndarray) -> float:
        """Fraction of rows 1..T-1 (row 0 is the shared initial state) with low ≤ speed ≤ high."""
        s = np.asarray(speed, dtype=np.float64)[1:]
        return float(np.mean((s >= self.low[1:]) & (s <= self.high[1:])))

    def mean_width(self) -> float:
        """Mean of high − low over rows 1..T-1 (m/s)."""
        return float(np.mean(self.high[1:] - self.low[1:]))


def sampled_rollouts(
    predictor,
    leader_speed: np.ndarray,
    leader_accel: np.ndarray,
    dt: float,
    speed0: float,
    gap0: float,
    accel0: float = 0.0,
    samples: int = 20,
    seed: int = 0,
    rho: float = 0.0,
) -> RolloutBand:
    """S = ``samples`` seeded rollouts along the recorded leader; their 5 %/50 %/95 % speed quantiles.

    ``rho``: the lag-1 correlation of each sample's standardized draws (:func:`ar1_noise`).
    """
    if not predictor.features.dynamic:
        raise ValueError(f"preset {predictor.features.preset!r} does not predict acceleration")
    vl = np.asarray(leader_speed, dtype=np.float64)
    al = np.asarray(leader_accel, dtype=np.float64)
    steps = vl.size
    eps = ar1_noise(np.random.default_rng(seed), steps - 1, samples, rho)
    speed = np.empty((steps, samples))
    gap = np.empty((steps, samples))
    speed[0], gap[0] = float(speed0), float(gap0)
    feedback_loop(predictor, vl, al, dt, eps, speed, gap, np.full(samples, float(accel0)))
    low, median, high = np.quantile(speed, (BAND[0], 0.5, BAND[1]), axis=1)
    return RolloutBand(low=low, median=median, high=high, speeds=speed.T.copy())


def sampled_track_rollouts(predictor, tracks, dt: float, samples: int = 20, seed: int = 0,
                           rho: float = 0.0) -> list[RolloutBand]:
    """:func:`sampled_rollouts` of many recorded stretches at once (B tracks × S samples a step).

    Each track (``leader_speed, leader_accel, speed, accel, gap`` arrays, e.g. a
    ``sim.recorded.calibration.windows`` window) is started from its recorded state (speed, gap, ā
    of row 0); shorter tracks are padded with their last leader row and cut back. One seeded
    stream for the whole batch: e has shape (T−1, B·S), AR(1) along time with ``rho``.
    """
    return lockstep_track_rollouts([predictor], tracks, dt, samples, [seed], [rho])[0]


def lockstep_track_rollouts(predictors, tracks, dt: float, samples: int, seeds, rhos) -> list[list[RolloutBand]]:
    """:func:`sampled_track_rollouts` of every predictor (its own ``seeds[i]``, ``rhos[i]``) on the same tracks,
    all P of them stepped together (:class:`~federated.model.gp.lockstep.Lockstep`, P·B·S columns a step).

    Each column's loop is its own: member i's bands are bit-identical to
    ``sampled_track_rollouts(predictors[i], tracks, dt, samples, seeds[i], rhos[i])``. Members
    reading different inputs step in separate groups (a lockstep shares each step's input rows).
    A member that knows headway settings (``for_setting``, e.g.
    :class:`~federated.model.kinds.setting_law.SettingLawModel`) drives each track by the model of the
    track's ``setting``: the tracks of one setting step together, on their columns of the member's
    one seeded stream.
    """
    predictors, seeds, rhos = list(predictors), list(seeds), list(rhos)
    if not len(predictors) == len(seeds) == len(rhos):
        raise ValueError(f"{len(predictors)} predictors need as many seeds and rhos, got {len(seeds)}, {len(rhos)}")
    for p in predictors:
        if not p.features.dynamic:
            raise ValueError(f"preset {p.features.preset!r} does not predict acceleration")
    tracks = list(tracks)
    if not tracks or not predictors:
        return [[] for _ in predictors]
    T, B = max(t.speed.size for t in tracks), len(tracks)
    eps = [ar1_noise(np.random.default_rng(s), T - 1, B * samples, r) for s, r in zip(seeds, rhos)]
    return _stepped(predictors, tracks, dt, samples, eps)


def _stepped(predictors, tracks, dt: float, samples: int, eps) -> list[list[RolloutBand]]:
    """The bands of :func:`lockstep_track_rollouts` from each member's draws ``eps[i]`` (≥ T−1 rows, B·S columns)."""
    P, B, S = len(predictors), len(tracks), samples
    out: list = [None] * P
    aware = [i for i, p in enumerate(predictors) if hasattr(p, "for_setting")]
    if aware:  # the plain members as one batch, each setting's tracks by the aware members' model of it
        plain = [i for i in range(P) if i not in aware]
        if plain:
            for i, bands in zip(plain, _stepped([predictors[i] for i in plain], tracks, dt, S, [eps[i] for i in plain])):
                out[i] = bands
        for i in aware:
            out[i] = [None] * B
        for setting in dict.fromkeys(t.setting for t in tracks):
            idx = [j for j, t in enumerate(tracks) if t.setting == setting]
            cols = np.concatenate([np.arange(j * S, (j + 1) * S) for j in idx])
            rows = max(tracks[j].speed.size for j in idx) - 1
            got = _stepped([predictors[i].for_setting(setting) for i in aware], [tracks[j] for j in idx], dt, S,
                           [eps[i][:rows, cols] for i in aware])
            for i, bands in zip(aware, got):
                for j, band in zip(idx, bands):
                    out[i][j] = band
        return out
    groups: dict[tuple, list[int]] = {}  # members step together only when they read the same inputs
    for i, p in enumerate(predictors):
        groups.setdefault(tuple(p.features.inputs), []).append(i)
    if len(groups) > 1:
        for idx in groups.values():
            for i, bands in zip(idx, _stepped([predictors[i] for i in idx], tracks, dt, S, [eps[i] for i in idx])):
                out[i] = bands
        return out
    T = max(t.speed.size for t in tracks)

    def padded(name: str) -> np.ndarray:  # (T, B·S), each track's column repeated S times
        out = np.empty((T, B))
        for j, t in enumerate(tracks):
            x = np.asarray(getattr(t, name), dtype=np.float64)
            out[: x.size, j], out[x.size:, j] = x, x[-1]
        return np.repeat(out, S, axis=1)

    vl, al = np.tile(padded("leader_speed"), (1, P)), np.tile(padded("leader_accel"), (1, P))
    draws = np.hstack([e[: T - 1] for e in eps])
    speed, gap = np.empty((T, P * B * S)), np.empty((T, P * B * S))
    speed[0] = np.tile(np.repeat([float(t.speed[0]) for t in tracks], S), P)
    gap[0] = np.tile(np.repeat([float(t.gap[0]) for t in tracks], S), P)
    a0 = np.tile(np.repeat([float(t.accel[0]) for t in tracks], S), P)
    feedback_loop(predictors[0] if P == 1 else Lockstep(predictors), vl, al, dt, draws, speed, gap, a0)
    for i in range(P):
        own = []
        for j, t in enumerate(tracks):
            c = (i * B + j) * S
            sp = speed[: t.speed.size, c:c + S]
            low, median, high = np.quantile(sp, (BAND[0], 0.5, BAND[1]), axis=1)
            own.append(RolloutBand(low=low, median=median, high=high, speeds=sp.T.copy()))
        out[i] = own
    return out
