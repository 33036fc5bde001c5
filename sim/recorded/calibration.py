"""Calibrate Eq. 1-2 to recorded car following by open-loop rollouts along the recorded leader.

The law (``sim.sumo.controllers.LinearACC``): d* = v·τ* + δ*, u = k_s·(gap − d*) + k_v·(v_L − v)
+ k_a·a; without actuator lag a = u/(1 − k_a), with lag τ_a·ȧ = u − a. A rollout starts
from the recorded state (gap, v, a) and feeds the model's own speed and gap back:

    [v, a](t_k+1) = exact ZOH map of the linear closed loop over the step, the leader's
                    acceleration a_L[k] = (v_L[k+1] − v_L[k])/dt held (LinearACC's physics,
                    :func:`step_maps`; tests/test_calibration.py proves it equal to
                    sim.sumo.engine.simulate with LinearACC);
    gap(t_k+1)   = gap(t_k) + dt·((v_L[k] + v_L[k+1]) − (v[k] + v[k+1]))/2  (the engine's
                    ballistic update),  v ≥ 0.

The acceleration limits of the calibrated class (:data:`A_MIN`, :data:`A_MAX`) lie beyond
every acceleration in the OpenACC recordings, so the law is never limited there; a
rollout step whose end acceleration leaves them is counted (``Scores.saturated``) and
clipped (first order, not LinearACC's RK4 sub-steps).

:func:`calibrate` minimises Σ(v − v_rec)² + w_gap²·Σ(gap − gap_rec)² over rollouts of
whole segments or of :func:`windows` (``fit_on``) with ``scipy.optimize.least_squares``
(bounded, trust-region reflective, forward-difference Jacobian computed as one batched
rollout) from seeded starts, and returns a :class:`~sim.config.experiment.VehicleClass` the engine
drives with LinearACC. :func:`score` rolls a class out and gives speed/gap RMSE and crash
counts (rollouts whose gap goes below 0); :func:`rollout_windows` gives the rollouts.
"""
from __future__ import annotations

import numbers
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm
from scipy.optimize import least_squares

from sim.config.arguments import ArgumentError, flag, integer, number
from sim.config.experiment import VehicleClass
from sim.datasets.trace import Trace, as_trace, trace_list
from sim.sumo.controllers import closed_loop_matrices  # the reference physics: the same (A, B) LinearACC discretises

WINDOW = 60.0  # s, the scoring windows of recorded car-following (the headline of every recorded score)
A_MIN = -6.0  # m/s², calibrated class limits: beyond every recorded acceleration (−4.6 … 1.9 m/s²)
A_MAX = 4.0
# θ = (k_s, k_v, k_a, τ*, δ*, τ_a) everywhere below; the fit frees FREE (+ τ_a with lag).
# k_a is not identifiable: with exact physics a = (k_s·Δd + k_v·Δv)/(1 − k_a) without lag,
# and τ_a/(1 − k_a)·ȧ = (k_s·Δd + k_v·Δv)/(1 − k_a) − a with lag, so only
# (k_s, k_v, τ_a)/(1 − k_a) are seen (and G(s) of sim.stability scales the same way). The
# fit holds k_a fixed (default 0); :func:`effective` maps any class onto that form.
PARAMS = ("k_s", "k_v", "k_a", "tau", "delta", "actuator_lag")
FREE = (0, 1, 3, 4)  # k_s, k_v, τ*, δ*
# bounds of θ (k_s 1/s², k_v 1/s, k_a −, τ* s, δ* m, τ_a s)
LOWER = np.array([1e-3, 0.0, -1.0, 0.1, 0.0, 0.02])
UPPER = np.array([2.0, 3.0, 0.9, 4.0, 30.0, 2.0])
# box the random starts are drawn from (inside the bounds)
START_LOW = np.array([0.02, 0.1, 0.0, 0.5, 2.0, 0.1])
START_HIGH = np.array([0.4, 1.2, 0.0, 2.5, 12.0, 0.8])
# the space parameters are averaged and pulled in (sim.fleet_calibration): φ = log(θ + SHIFT)
# (k_v and δ* may reach their lower bound 0, k_a ≥ −1)
SHIFT = np.array([0.0, 0.01, 1.0, 0.0, 1.0, 0.0])


#: a parameter within this fraction of its bound interval (UPPER − LOWER) of a bound is on that bound
BOUND_TOLERANCE = 1e-6


def fitted(lag: bool) -> tuple[int, ...]:
    """Indices into θ of the parameters a fit frees: :data:`FREE`, + τ_a with actuator lag."""
    return FREE + ((5,) if lag else ())


def bound_side(x: float, lo: float, hi: float) -> str | None:
    """"lower" or "upper" when ``x`` lies on that bound of [lo, hi] (within :data:`BOUND_TOLERANCE`), else None."""
    tol = BOUND_TOLERANCE * (hi - lo)
    return "lower" if x <= lo + tol else "upper" if x >= hi - tol else None


def at_bounds(theta: Sequence[float], lag: bool) -> dict[str, str]:
    """{parameter name: "lower" | "upper"} of the fitted parameters of θ (:func:`fitted`) that lie on a bound
    of :data:`LOWER`/:data:`UPPER`, in θ order: where the fit stopped at the edge of the box, not at a minimum
    inside it."""
    th = np.asarray(theta, dtype=np.float64)
    sides = {PARAMS[i]: bound_side(float(th[i]), float(LOWER[i]), float(UPPER[i])) for i in fitted(lag)}
    return {name: side for name, side in sides.items() if side is not None}


def to_space(theta) -> np.ndarray:
    """φ = log(θ + SHIFT) of θ (..., 6); the space of the fleet prior and the personalization penalty."""
    return np.log(np.asarray(theta, dtype=np.float64) + SHIFT)


def from_space(phi) -> np.ndarray:
    """θ = exp(φ) − SHIFT, the inverse of :func:`to_space`."""
    return np.exp(np.asarray(phi, dtype=np.float64)) - SHIFT


def windows(tracks: Sequence, window: float, dt: float) -> list[Trace]:
    """Consecutive windows of ``window`` s of every track, each to be started from its recorded state.

    A remainder shorter than window/2 joins the last window; a track shorter than the
    window is one window. ``window`` = inf gives the tracks whole.
    """
    out = []
    for t in (as_trace(x, step_length=dt) for x in tracks):
        if not np.isfinite(window):
            out.append(t)
            continue
        n = max(1, int(round(window / dt)))
        cuts = list(range(0, t.rows, n))
        if len(cuts) > 1 and t.rows - cuts[-1] < n / 2:
            cuts.pop()
        for a, b in zip(cuts, cuts[1:] + [t.rows]):
            out.append(t.window(a, b))
    return out


def params_of(vc: VehicleClass) -> np.ndarray:
    """θ = (k_s, k_v, k_a, τ*, δ*, τ_a) of a class."""
    return np.array([vc.k_s, vc.k_v, vc.k_a, vc.tau, vc.delta, vc.actuator_lag])


def effective(vc: VehicleClass, k_a: float = 0.0) -> np.ndarray:
    """θ of the class that drives exactly like ``vc`` but has the given k_a: (k_s, k_v, τ_a)·(1 − k_a)/(1 − k_a(vc))."""
    th = params_of(vc)
    f = (1.0 - k_a) / (1.0 - vc.k_a)
    th[[0, 1, 5]] *= f
    th[2] = k_a
    return th


def vehicle_class(name: str, theta: Sequence[float], lag: bool) -> VehicleClass:
    """The class of θ = (k_s, k_v, k_a, τ*, δ*, τ_a) with the calibration limits (τ_a ignored without lag)."""
    th = [float(x) for x in theta]
    return VehicleClass(name=name, K=(th[0], th[1], th[2]), tau=th[3], delta=th[4], a_min=A_MIN, a_max=A_MAX,
                        actuator_lag=th[5] if lag else 0.0)


def step_maps(theta: np.ndarray, dt: float, lag: bool) -> np.ndarray:
    """Rows of the exact ZOH map giving v(dt) and a(dt) from z = [gap, v_L, v, (a), a_L, 1].

    ``theta`` (P, 6) → array (P, 2, 5), or (P, 2, 6) with lag. Without lag a(dt) is the algebraic
    u/(1 − k_a) at the end state; with lag it is the state's a.
    """
    theta = np.atleast_2d(theta)
    k = 4 if lag else 3
    out = np.empty((theta.shape[0], 2, k + 2))
    aug = np.zeros((theta.shape[0], k + 3, k + 3))
    loops = [closed_loop_matrices(vehicle_class("fit", th, lag)) for th in theta]
    for p, (A, B, _, _) in enumerate(loops):
        aug[p, :k, :k], aug[p, :k, k:] = A, B
    E_all = expm(aug * dt)[:, :k]  # [x(dt)] = E @ [x; w], w = [a_L, 1, bias]; one stacked call
    for p, (_, _, c_u, d_u) in enumerate(loops):
        E = E_all[p]
        v_row = E[2, : k + 2]
        if lag:
            a_row = E[3, : k + 2]
        else:  # a(dt) = c_u·x(dt) + d_u·w
            a_row = c_u @ E[:, : k + 2]
            a_row[k:] += d_u[:2]
        out[p, 0], out[p, 1] = v_row, a_row
    return out


def padded_batch(tracks: Sequence[Trace]) -> dict[str, np.ndarray]:
    """Traces padded to a common length (T, B), with the mask of real samples: the arrays every rollout
    here reads (leader_speed, leader_accel, speed, accel, gap; after a trace's end its last value, the
    leader's acceleration 0)."""
    T = max(t.rows for t in tracks)
    B = len(tracks)
    arr = {k: np.zeros((T, B)) for k in ("leader_speed", "leader_accel", "speed", "accel", "gap")}
    mask = np.zeros((T, B), bool)
    for j, t in enumerate(tracks):
        n = t.rows
        for k in arr:
            x = getattr(t, k)
            arr[k][:n, j] = x
            arr[k][n:, j] = x[-1]
        arr["leader_accel"][n - 1:, j] = 0.0
        mask[:n, j] = True
    arr["mask"] = mask
    return arr


def rollout(theta: np.ndarray, batch: dict[str, np.ndarray], dt: float, lag: bool) -> tuple[np.ndarray, np.ndarray, int]:
    """Speeds and gaps (T, P, B) of P parameter sets on B tracks, each started from its recorded state.

    Also returns the number of (step, set, track) whose end acceleration left [A_MIN, A_MAX].
    While the law stays unlimited (and v ≥ 0) the rollout is linear and time-invariant:
    s[k+1] = Φ·s[k] + Γ·u[k], s = [gap, v, (a)], u = [v_L[k], v_L[k+1], a_L[k], 1]; it is run
    per eigenmode of Φ as a first-order recursion (``scipy.signal.lfilter``, one call per
    mode for all tracks). A parameter set whose modal run leaves the limits, goes below
    v = 0 or whose Φ is ill-conditioned to diagonalise is rerun by :func:`rollout_steps`
    (the step-by-step reference, which clips).
    """
    theta = np.atleast_2d(theta)
    T, B = batch["leader_speed"].shape
    speeds = np.empty((T, theta.shape[0], B))
    gaps = np.empty_like(speeds)
    saturated = 0
    maps = step_maps(theta, dt, lag)
    for p in range(theta.shape[0]):
        got = _rollout_modal(maps[p], batch, dt, lag)
        if got is None:
            v, g, sat = rollout_steps(theta[p:p + 1], batch, dt, lag, maps=maps[p:p + 1])
            got = (v[:, 0], g[:, 0])
            saturated += sat
        speeds[:, p], gaps[:, p] = got
    return speeds, gaps, saturated


def _rollout_modal(m: np.ndarray, batch: dict[str, np.ndarray], dt: float, lag: bool):
    """(speeds, gaps) (T, B) of one parameter set by modal recursions, or None (see :func:`rollout`)."""
    from scipy.signal import lfilter

    k = 4 if lag else 3
    h = dt / 2
    # z = [gap, v_L, v, (a), a_L, 1]; state s = [gap, v, (a)]; input u = [v_L[k], v_L[k+1], a_L[k], 1]
    idx_s = [0, 2] + ([3] if lag else [])
    n = len(idx_s)
    phi = np.zeros((n, n))
    gam = np.zeros((n, 4))
    for r, row in ((1, m[0]), (2, m[1])):
        if r < n:
            phi[r] = row[idx_s]
            gam[r] = [row[1], 0.0, row[k], row[k + 1]]
    phi[0] = -h * phi[1]
    phi[0, 0] += 1.0
    phi[0, 1] -= h
    gam[0] = -h * gam[1] + np.array([h, h, 0.0, 0.0])
    lam, V = np.linalg.eig(phi)
    if np.linalg.cond(V) > 1e6:
        return None
    W = np.linalg.inv(V)
    vl, al = batch["leader_speed"], batch["leader_accel"]
    T, B = vl.shape
    u = np.stack([vl[:-1].T, vl[1:].T, al[:-1].T, np.ones((B, T - 1))])  # (4, B, T−1)
    f = ((W @ gam) @ u.reshape(4, -1)).reshape(n, B, T - 1)  # modal inputs
    s0 = np.stack([batch["gap"][0], batch["speed"][0]] + ([batch["accel"][0]] if lag else []))  # (n, B)
    q0 = W @ s0
    q = np.empty((n, B, T), dtype=complex)
    q[:, :, 0] = q0
    for j in range(n):
        q[j, :, 1:] = lfilter([1.0], [1.0, -lam[j]], f[j], axis=1, zi=(lam[j] * q0[j])[:, None])[0]
    s = (V @ q.reshape(n, -1)).real.reshape(n, B, T).transpose(0, 2, 1)  # (n, T, B)
    s[:, 0] = s0  # the recorded start exactly (V·W·s0 rounds)
    gaps, speeds = s[0], s[1]
    if lag:  # a(t_k+1), k = 0..T−2: what rollout_steps checks against the limits
        a = s[2][1:]
    else:
        a = m[1][0] * gaps[:-1] + m[1][1] * vl[:-1] + m[1][2] * speeds[:-1] + m[1][3] * al[:-1] + m[1][4]
    if not (np.isfinite(s).all() and speeds.min() >= 0.0 and a.min() >= A_MIN and a.max() <= A_MAX):
        return None
    return speeds, gaps


def rollout_steps(theta: np.ndarray, batch: dict[str, np.ndarray], dt: float, lag: bool,
                  maps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`rollout` step by step (the reference; clips the law at [A_MIN, A_MAX] and v at 0)."""
    maps = step_maps(theta, dt, lag) if maps is None else maps
    P = maps.shape[0]
    vl, al = batch["leader_speed"], batch["leader_accel"]
    T, B = vl.shape
    k = 4 if lag else 3
    mv = [maps[:, 0, j][:, None] for j in range(k + 2)]
    ma = [maps[:, 1, j][:, None] for j in range(k + 2)]
    g = np.repeat(batch["gap"][0][None, :], P, axis=0)
    v = np.repeat(batch["speed"][0][None, :], P, axis=0)
    a = np.repeat(batch["accel"][0][None, :], P, axis=0)
    speeds = np.empty((T, P, B))
    gaps = np.empty((T, P, B))
    speeds[0], gaps[0] = v, g
    saturated = 0
    half = dt / 2
    for t in range(T - 1):
        vl0, vl1, al0 = vl[t], vl[t + 1], al[t]
        v_new = mv[0] * g + mv[1] * vl0 + mv[2] * v + mv[k] * al0 + mv[k + 1]
        a_new = ma[0] * g + ma[1] * vl0 + ma[2] * v + ma[k] * al0 + ma[k + 1]
        if lag:
            v_new += mv[3] * a
            a_new += ma[3] * a
        out = (a_new < A_MIN) | (a_new > A_MAX)
        if out.any():
            saturated += int(out.sum())
            a_clip = np.clip(a, A_MIN, A_MAX)
            v_new = np.where(out, v + a_clip * dt, v_new)
            a_new = np.clip(a_new, A_MIN, A_MAX)
        v_new = np.maximum(v_new, 0.0)
        g = g + half * ((vl0 + vl1) - (v + v_new))
        v, a = v_new, a_new
        speeds[t + 1], gaps[t + 1] = v, g
    return speeds, gaps, saturated


@dataclass(frozen=True)
class Scores:
    """Rollout errors against the recording, pooled over every sample of every rollout."""

    speed_rmse: float  # m/s
    gap_rmse: float  # m
    rollouts: int
    crashes: int  # rollouts whose gap went below 0
    min_gap: float  # m
    samples: int
    saturated: int  # steps whose end acceleration left [A_MIN, A_MAX] (clipped)

    def as_dict(self) -> dict:
        return {"speed_rmse": self.speed_rmse, "gap_rmse": self.gap_rmse, "rollouts": self.rollouts,
                "crashes": self.crashes, "min_gap": self.min_gap, "samples": self.samples,
                "saturated": self.saturated}


@dataclass(frozen=True)
class WindowRollout:
    """One rollout of a class from a window's recorded state: the window and the model's speed/gap (T,)."""

    track: Trace
    speed: np.ndarray  # m/s
    gap: np.ndarray  # m
    first_collision: float | None  # s from the window's start, first gap < 0


def rollout_windows(vc: VehicleClass, tracks: Sequence, dt: float, window: float = WINDOW) -> list[WindowRollout]:
    """Roll ``vc`` out on every ``window``-s window of ``tracks`` (inf: whole tracks), each from its recorded state."""
    ws = windows(tracks, window, dt)
    batch = padded_batch(ws)
    speeds, gaps, _ = rollout(params_of(vc)[None], batch, dt, vc.actuator_lag > 0)
    out = []
    for j, w in enumerate(ws):
        g = gaps[: w.rows, 0, j]
        below = np.flatnonzero(g < 0)
        out.append(WindowRollout(w, speeds[: w.rows, 0, j].copy(), g.copy(),
                                 float(below[0] * dt) if below.size else None))
    return out


def score(vc: VehicleClass, tracks: Sequence, dt: float, window: float = np.inf) -> Scores:
    """Roll ``vc`` out on ``tracks`` (whole, or in ``window``-s windows from the recorded state) and score it."""
    ws = windows(tracks, window, dt)
    batch = padded_batch(ws)
    lag = vc.actuator_lag > 0
    speeds, gaps, sat = rollout(params_of(vc)[None], batch, dt, lag)
    m = batch["mask"]
    ev = (speeds[:, 0] - batch["speed"])[m]
    eg = (gaps[:, 0] - batch["gap"])[m]
    g = np.where(m, gaps[:, 0], np.inf)
    return Scores(speed_rmse=float(np.sqrt(np.mean(ev ** 2))), gap_rmse=float(np.sqrt(np.mean(eg ** 2))),
                  rollouts=len(ws), crashes=int((g.min(axis=0) < 0).sum()), min_gap=float(g.min()),
                  samples=int(m.sum()), saturated=sat)


@dataclass(frozen=True)
class Calibration:
    """A fitted class and how it was found."""

    vehicle_class: VehicleClass
    speed_rmse: float  # m/s, on the rollouts it was fitted to
    gap_rmse: float  # m
    cost: float  # ½·Σ r², r = [v − v_rec, w_gap·(gap − gap_rec)]/√N
    fit_on: str  # "segments" or "windows:<s>"
    starts: int
    nfev: int  # rollouts evaluated (Jacobian columns included)
    start_costs: tuple[float, ...]  # final cost from each refined start, in start order
    at_bounds: tuple[str, ...] = ()  # fitted parameters that ended on a bound (LOWER/UPPER)

    def as_dict(self) -> dict:
        vc = self.vehicle_class
        return {"K": list(vc.K), "tau": vc.tau, "delta": vc.delta, "actuator_lag": vc.actuator_lag,
                "a_min": vc.a_min, "a_max": vc.a_max, "speed_rmse": self.speed_rmse, "gap_rmse": self.gap_rmse,
                "cost": self.cost, "fit_on": self.fit_on, "starts": self.starts, "nfev": self.nfev,
                "start_costs": list(self.start_costs), "at_bounds": list(self.at_bounds)}


def least_squares_batched(residuals: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, lo: np.ndarray,
                          hi: np.ndarray, max_nfev: int = 200):
    """``scipy.optimize.least_squares`` (bounded trust-region reflective, x_scale "jac", tolerances 1e-8)
    from ``x0`` on ``residuals``, which maps P parameter sets (P, n) to their residual vectors (P, m) in
    one batched rollout: the forward-difference Jacobian is one call on n + 1 sets (steps 1e-6·max(1, |x|),
    taken backwards where a step would leave ``hi``). Returns scipy's result."""
    def jac(x: np.ndarray) -> np.ndarray:
        h = 1e-6 * np.maximum(1.0, np.abs(x))
        step = np.where(x + h > hi, -h, h)
        r = residuals(np.vstack([x, x + np.diag(step)]))
        return ((r[1:] - r[0]) / step[:, None]).T

    return least_squares(lambda x: residuals(x[None])[0], x0, jac=jac, bounds=(lo, hi), method="trf",
                         x_scale="jac", ftol=1e-8, xtol=1e-8, gtol=1e-8, max_nfev=max_nfev)


def calibrate(tracks: Sequence, step_length: float, *, name: str = "calibrated", lag: bool = False,
              fit_on: float = np.inf, gap_weight: float = 0.1, starts: int = 8, candidates: int = 64,
              seed: int = 0, k_a: float = 0.0, prior: Sequence[float] | None = None,
              prior_weight: float = 0.0, init: Sequence[Sequence[float]] = ()) -> Calibration:
    """Fit k_s, k_v, τ*, δ* (+ τ_a if ``lag``; k_a held, see FREE) to ``tracks`` by open-loop rollouts.

    ``fit_on``: window length (s) of the fitted rollouts (inf: whole tracks).
    ``candidates`` seeded random parameter sets are scored in one batched rollout; the best
    ``starts`` are refined by least_squares; the lowest cost wins.
    ``prior`` θ̄ (6,) with ``prior_weight`` ω ((m/s)²) adds the personalization penalty
    ω·‖φ − φ̄‖² over the fitted parameters, φ = :func:`to_space` (θ̄ joins the candidates).
    ``init``: further full θ (6,) to join the candidates (warm starts).

    ``tracks``: one trace or a list (:func:`sim.datasets.trace.trace_list`), finite, each sampled at
    ``step_length`` s. A bad argument raises :class:`~sim.config.arguments.ArgumentError` naming it.
    """
    tracks, dt = _checked_arguments(tracks, step_length, lag=lag, fit_on=fit_on, gap_weight=gap_weight, starts=starts,
                                    candidates=candidates, seed=seed, k_a=k_a, prior=prior, prior_weight=prior_weight,
                                    init=init)
    free = np.array(fitted(lag))
    lo, hi = LOWER[free], UPPER[free]
    base = np.array([0.0, 0.0, k_a, 0.0, 0.0, 0.0])

    def full(x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(x)
        th = np.repeat(base[None], x.shape[0], axis=0)
        th[:, free] = x
        return th
    batch = padded_batch(windows(tracks, fit_on, dt))
    m = batch["mask"]
    N = int(m.sum())
    scale = 1.0 / np.sqrt(N)
    w = float(gap_weight)
    evals = 0
    pull = np.sqrt(2.0 * float(prior_weight)) if prior is not None else 0.0
    phi_bar = to_space(np.asarray(prior, dtype=np.float64))[free] if prior is not None else None

    def residuals(theta: np.ndarray) -> np.ndarray:
        """(P, 2N) residual vectors of P parameter sets."""
        nonlocal evals
        speeds, gaps, _ = rollout(full(theta), batch, dt, lag)
        evals += theta.shape[0]
        ev = (speeds - batch["speed"][:, None, :]).transpose(1, 0, 2)[:, m]
        eg = (gaps - batch["gap"][:, None, :]).transpose(1, 0, 2)[:, m]
        r = np.concatenate([ev, w * eg], axis=1) * scale
        if pull > 0.0:  # ½·Σ(pull·Δφ)² = ω·‖φ − φ̄‖²
            r = np.concatenate([r, pull * (to_space(full(theta))[:, free] - phi_bar)], axis=1)
        return np.where(np.isfinite(r), r, 1e3)

    rng = np.random.default_rng(seed)
    cand = START_LOW[free] + rng.random((candidates, free.size)) * (START_HIGH[free] - START_LOW[free])
    extra = ([prior] if prior is not None else []) + list(init)
    if extra:
        cand = np.vstack([np.clip(np.asarray(extra, dtype=np.float64)[:, free], lo, hi), cand])
    cand_cost = 0.5 * (residuals(cand) ** 2).sum(axis=1)
    order = np.argsort(cand_cost, kind="stable")[:starts]
    best, finals = None, []
    for x0 in cand[order]:
        res = least_squares_batched(residuals, x0, lo, hi)
        finals.append(float(res.cost))
        if best is None or res.cost < best.cost:
            best = res
    vc = vehicle_class(name, full(best.x)[0], lag)
    scores = score(vc, windows(tracks, fit_on, dt), dt)
    return Calibration(vehicle_class=vc, speed_rmse=scores.speed_rmse, gap_rmse=scores.gap_rmse,
                       cost=float(best.cost), fit_on="segments" if not np.isfinite(fit_on) else f"windows:{fit_on:g}",
                       starts=len(finals), nfev=evals, start_costs=tuple(finals),
                       at_bounds=tuple(at_bounds(full(best.x)[0], lag)))


def _theta_argument(argument: str, value) -> np.ndarray:
    """A full θ (k_s, k_v, k_a, τ*, δ*, τ_a): 6 finite numbers."""
    try:
        theta = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        theta = None
    if theta is None or theta.shape != (len(PARAMS),) or not np.isfinite(theta).all():
        raise ArgumentError(argument, f"must be θ = ({', '.join(PARAMS)}), {len(PARAMS)} finite numbers, got {value!r}")
    return theta


def _checked_arguments(tracks, step_length, *, lag, fit_on, gap_weight, starts, candidates, seed, k_a, prior,
                       prior_weight, init) -> tuple[list[Trace], float]:
    """:func:`calibrate`'s arguments checked (the words of the config keys they come from): its tracks and dt."""
    dt = number("step_length", step_length, 0.0, strict=True)
    flag("lag", lag)
    if isinstance(fit_on, bool) or not isinstance(fit_on, numbers.Real) or not fit_on > 0:
        raise ArgumentError("fit_on", f"must be a window length > 0 s, or inf for whole tracks, got {fit_on!r}")
    number("gap_weight", gap_weight, 0.0, strict=False)
    integer("starts", starts, 1)
    integer("candidates", candidates, 0)
    integer("seed", seed, 0)
    if number("k_a", k_a, -np.inf, strict=False) >= 1.0:
        raise ArgumentError("k_a", f"must be < 1 (a = u/(1 − k_a)), got {k_a!r}")
    if prior is not None:
        _theta_argument("prior", prior)
    number("prior_weight", prior_weight, 0.0, strict=False)
    for i, theta in enumerate(init):
        _theta_argument(f"init[{i}]", theta)
    if candidates == 0 and prior is None and not len(init):
        raise ArgumentError("candidates", "is 0 with no init and no prior: nothing to start the fit from")
    traces = trace_list(tracks, "tracks", step_length=dt)
    for i, t in enumerate(traces):
        own = float(np.median(np.diff(t.time)))
        for step in (t.step_length, own):
            if abs(step - dt) > 1e-6 + 1e-4 * dt:  # the tolerance a recorded file's period gets (sim.recorded.pairs_format)
                raise ArgumentError("step_length", f"{dt:g} s is not the time step of tracks[{i}] ({step:g} s): "
                                                   "give the tracks' own step")
    return traces, dt


#: what a headway setting's scale λ multiplies in d* = v·τ* + δ* (indices into θ): the whole desired
#: distance, d*_λ = λ·(v·τ* + δ*), or the time gap only, d*_λ = λ·v·τ* + δ*
SETTING_EFFECTS = {"distance": (3, 4), "time_gap": (3,)}


def effect_index(effect: str) -> list[int]:
    """The θ indices a setting's scale multiplies (:data:`SETTING_EFFECTS`); ValueError naming the known ones."""
    if effect not in SETTING_EFFECTS:
        raise ValueError(f"setting effect {effect!r}: known {', '.join(SETTING_EFFECTS)}")
    return list(SETTING_EFFECTS[effect])  # a list: numpy reads a tuple as one index per axis


def scaled_theta(theta: Sequence[float], log_scale: float, effect: str = "distance") -> np.ndarray:
    """θ with the desired distance d* = v·τ* + δ* scaled by λ = exp(``log_scale``): (τ*, δ*) → λ·(τ*, δ*)
    (``effect`` "distance"), or τ* → λ·τ* ("time_gap")."""
    th = np.array(theta, dtype=np.float64)
    th[effect_index(effect)] *= float(np.exp(log_scale))
    return th


#: bounds of a group's log λ in :func:`calibrate_scaled` (λ from 0.22 to 4.5)
LOG_SCALE_BOUND = 1.5


def calibrate_scaled(groups: Mapping[str, Sequence], step_length: float, init: Sequence[float], *,
                     free: Sequence[str], fixed: Mapping[str, float] | None = None, lag: bool = True,
                     gap_weight: float = 0.1, max_nfev: int = 200, effect: str = "distance",
                     prior: Sequence[float] | None = None, prior_scales: Mapping[str, float] | None = None,
                     prior_weight: float = 0.0) -> tuple[np.ndarray, dict[str, float], float]:
    """One law for several groups of tracks that differ only in their desired distance.

    Group g drives θ with d*_g = λ_g·(v·τ* + δ*) (:func:`scaled_theta`; ``effect`` "time_gap":
    d*_g = λ_g·v·τ* + δ*): k_s, k_v, τ*, δ* (+ τ_a)
    are fitted on every group's whole tracks together, log λ_g for the groups in ``free``
    (one each, within ±:data:`LOG_SCALE_BOUND`); a group not in ``free`` takes ``fixed[g]`` (0:
    the reference, λ = 1). Cost as :func:`calibrate` (speed and w_gap·gap residuals of every
    rollout, pooled over the groups). One trust-region refinement from ``init`` θ (6,) and λ = 1.
    ``prior`` θ̄ (6,) and ``prior_scales`` {group: log λ̄} with ``prior_weight`` ω ((m/s)²) add the
    personalization penalty ω·(‖φ − φ̄‖² + Σ_g (log λ_g − log λ̄_g)²) over the fitted parameters
    (φ = :func:`to_space`; the sum over the free groups ``prior_scales`` names), as :func:`calibrate`.
    Returns (θ at λ = 1, {group: log λ} of every group, final cost).
    """
    dt = float(step_length)
    scaled = effect_index(effect)
    fixed = dict(fixed or {})
    names = [g for g in groups if len(groups[g])]
    free = [g for g in free if g in names]
    for g in names:
        if g not in free and g not in fixed:
            raise ValueError(f"group {g!r}: neither free nor fixed")
    free_th = np.array(fitted(lag))
    lo = np.concatenate([LOWER[free_th], np.full(len(free), -LOG_SCALE_BOUND)])
    hi = np.concatenate([UPPER[free_th], np.full(len(free), LOG_SCALE_BOUND)])
    base = np.asarray(init, dtype=np.float64)
    batches = {g: padded_batch([as_trace(t, step_length=dt) for t in groups[g]]) for g in names}
    N = sum(int(b["mask"].sum()) for b in batches.values())
    scale = 1.0 / np.sqrt(N)
    w = float(gap_weight)
    pull = np.sqrt(2.0 * float(prior_weight)) if prior is not None else 0.0
    phi_bar = to_space(np.asarray(prior, dtype=np.float64))[free_th] if prior is not None else None
    pulled = [i for i, g in enumerate(free) if g in (prior_scales or {})]
    log_bar = np.array([float(prior_scales[free[i]]) for i in pulled]) if pulled else np.zeros(0)

    def split(x: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        x = np.atleast_2d(x)
        th = np.repeat(base[None], x.shape[0], axis=0)
        th[:, free_th] = x[:, : free_th.size]
        logs = {g: x[:, free_th.size + i] for i, g in enumerate(free)}
        logs.update({g: np.full(x.shape[0], float(fixed[g])) for g in names if g not in free})
        return th, logs

    def residuals(x: np.ndarray) -> np.ndarray:
        th, logs = split(x)
        parts = []
        for g in names:
            b = batches[g]
            m = b["mask"]
            tg = th.copy()
            tg[:, scaled] *= np.exp(logs[g])[:, None]
            speeds, gaps, _ = rollout(tg, b, dt, lag)
            parts.append((speeds - b["speed"][:, None, :]).transpose(1, 0, 2)[:, m])
            parts.append(w * (gaps - b["gap"][:, None, :]).transpose(1, 0, 2)[:, m])
        r = np.concatenate(parts, axis=1) * scale
        if pull > 0.0:  # ½·Σ(pull·Δ)² = ω·(‖φ − φ̄‖² + Σ (log λ − log λ̄)²)
            r = np.concatenate([r, pull * (to_space(th)[:, free_th] - phi_bar),
                                pull * (x[:, free_th.size + np.array(pulled, dtype=int)] - log_bar)], axis=1)
        return np.where(np.isfinite(r), r, 1e3)

    x0 = np.concatenate([np.clip(base[free_th], LOWER[free_th], UPPER[free_th]), np.zeros(len(free))])
    res = least_squares_batched(residuals, x0, lo, hi, max_nfev)
    th, logs = split(res.x)
    return th[0], {g: float(v[0]) for g, v in logs.items()}, float(res.cost)
