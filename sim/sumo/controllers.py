"""Follower controllers: the interface and the paper's linear ACC law (Eq. 1-2).

A controller drives one or more followers, batched: the engine calls ``command`` once per
step with arrays of shape (n,) and applies the returned speeds through SUMO. A learned
model implements the same protocol.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Protocol, runtime_checkable

import numpy as np
from numpy.lib.stride_tricks import as_strided

from sim.config.experiment import VehicleClass

# Intra-step check points of the exact (unsaturated) solution: the command must stay
# inside [a_min, a_max] and the speed >= 0 at t = j·dt/CHECK_POINTS, j = 0..CHECK_POINTS,
# else that follower is integrated with fine RK4 sub-steps. The closed loop of Eq. 1-2 is
# a low-order linear system (real poles for the paper's classes), so between check points
# the command can leave the limits only by a sliver.
CHECK_POINTS = 8
# RK4 sub-step (s) for saturating followers: at most this, and at most 0.5/|fastest pole|.
RK4_MAX_SUBSTEP = 0.002
SCALAR_RK4_MAX = 32  # saturating followers integrated one at a time on floats, up to this many (LinearACC._rk4)


@dataclass(frozen=True)
class FollowerState:
    """State of the followers one controller drives, at the start of a step (SI units)."""

    time: float                 # s, at the start of the step
    gap: np.ndarray             # m, bumper-to-bumper to the leader
    speed: np.ndarray           # m/s
    accel: np.ndarray           # m/s^2
    leader_speed: np.ndarray    # m/s
    leader_accel: np.ndarray    # m/s^2 (held constant over the step)


@runtime_checkable
class Controller(Protocol):
    """State in, speed command out (see docs/ARCHITECTURE.md).

    Optional: an attribute ``accel`` (np.ndarray) holding each follower's acceleration at
    the end of the last commanded step; the engine reports it as the follower's
    acceleration (and passes it back as ``FollowerState.accel``), else it uses
    (v_new − v_old)/dt.
    """

    def reset(self, state: FollowerState) -> None: ...

    def command(self, state: FollowerState, dt: float) -> np.ndarray:
        """Speed (m/s) each follower must have at the end of the step."""
        ...


@dataclass(frozen=True)
class _Discretisation:
    """Exact ZOH maps of the unsaturated closed loop over one step and at the check points.

    State x = [gap, v_leader, v] (+ [a] with actuator lag), inputs w = [a_leader, 1, bias]
    held over the step (the 1 carries −k_s·δ*, the bias the sensor noise term).
    ``matrix`` maps z = [x; w] to the rows [x(dt); a(dt); checks], where the checks
    u(t_j) − a_min, a_max − u(t_j), v(t_j) (u the unclipped command, j = 0..m) and the
    leader's v_leader(dt) must all be >= 0 for the exact map to hold over the step.
    """

    matrix: np.ndarray
    n_state: int
    substeps: int


def closed_loop_matrices(vc: VehicleClass) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C_u, D_u) of the unsaturated law; u = C_u x + D_u w."""
    ks, kv, ka = vc.K
    lin = np.array([ks, kv, -(ks * vc.tau + kv)])  # coefficients of gap, v_leader, v in k_s·Δd + k_v·Δv
    if vc.actuator_lag > 0:
        # u = k_s Δd + k_v Δv + k_a a + bias; ȧ = (u − a)/τ_a
        c_u = np.append(lin, ka)
        d_u = np.array([0.0, -ks * vc.delta, 1.0])
        A = np.zeros((4, 4))
        A[0, 1], A[0, 2], A[2, 3] = 1.0, -1.0, 1.0
        A[3] = c_u / vc.actuator_lag
        A[3, 3] -= 1.0 / vc.actuator_lag
        B = np.zeros((4, 3))
        B[1, 0] = 1.0
        B[3] = d_u / vc.actuator_lag
        return A, B, c_u, d_u
    # no lag: a = u solves a = clip((k_s Δd + k_v Δv + bias)/(1 − k_a)) (k_a < 1)
    c = 1.0 / (1.0 - ka)
    c_u = c * lin
    d_u = c * np.array([0.0, -ks * vc.delta, 1.0])
    A = np.zeros((3, 3))
    A[0, 1], A[0, 2] = 1.0, -1.0
    A[2] = c_u
    B = np.zeros((3, 3))
    B[1, 0] = 1.0
    B[2] = d_u
    return A, B, c_u, d_u


@lru_cache(maxsize=128)
def _discretise(vc: VehicleClass, dt: float) -> _Discretisation:
    """Computed once per (class, step length); LinearACC instances keep their own lookup too."""
    # the exact ZOH that python-control's sample_system runs (scipy's cont2discrete), called
    # directly: the same matrices bit for bit, ~30x faster (a fleet has a class per vehicle)
    from scipy.signal import cont2discrete

    A, B, c_u, d_u = closed_loop_matrices(vc)
    k = A.shape[0]
    one = k + 1  # column of the constant input 1 in z
    sys = (A, B, np.eye(k), np.zeros((k, 3)))
    maps = [np.hstack([np.eye(k), np.zeros((k, 3))])]
    for j in range(1, CHECK_POINTS + 1):
        ad, bd = cont2discrete(sys, dt * j / CHECK_POINTS, method="zoh")[:2]
        maps.append(np.hstack([ad, bd]))
    u_rows = []
    for M in maps:  # u(t) = C_u x(t) + D_u w
        row = c_u @ M
        row[k:] += d_u
        u_rows.append(row)
    u = np.vstack(u_rows)
    above_min, below_max = u.copy(), -u
    above_min[:, one] -= vc.a_min
    below_max[:, one] += vc.a_max
    speeds = np.vstack([M[2] for M in maps])
    a_end = maps[-1][3] if k == 4 else u_rows[-1]
    leader_end = np.zeros(k + 3)  # v_leader + a_leader·dt >= 0: the predicted leader does not reverse
    leader_end[1], leader_end[k] = 1.0, dt
    matrix = np.vstack([maps[-1], a_end, above_min, below_max, speeds, leader_end])
    fastest = float(np.max(np.abs(np.linalg.eigvals(A)))) or 1.0
    h = min(RK4_MAX_SUBSTEP, 0.5 / fastest)
    return _Discretisation(matrix=np.ascontiguousarray(matrix), n_state=k,
                           substeps=max(1, math.ceil(dt / h - 1e-9)))


class LinearACC:
    """Eq. 1-2 for every follower it drives, integrated exactly within each step.

    d* = v·τ* + δ*, Δd = gap − d*, Δv = v_leader − v, u = k_s·Δd + k_v·Δv + k_a·a,
    a = clip(u, a_min, a_max) (without lag: a = clip((k_s·Δd + k_v·Δv)/(1 − k_a)); with
    lag: ȧ = (clip(u) − a)/τ_a), v̇ = a, ġap = v_leader − v, v ≥ 0. The leader's
    acceleration is held over the step. Followers whose command stays inside the limits
    (and speed >= 0) over the step advance by the exact ZOH map (python-control,
    computed once per step length: one matrix product for all followers); the others by
    RK4 sub-steps of at most 2 ms.

    Sensor noise (``noise_gap``, ``noise_speed``) is drawn once per step and follower from
    a generator seeded with ``seed`` (re-seeded on ``reset``), and held over the step.
    After ``command``, ``accel`` holds each follower's acceleration at the end of the step.
    """

    def __init__(self, vehicle_class: VehicleClass, seed: int = 0):
        self.vehicle_class = vehicle_class
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._noisy = vehicle_class.noise_gap > 0 or vehicle_class.noise_speed > 0
        self._discretisations: dict[float, _Discretisation] = {}
        self._z: np.ndarray | None = None  # [x; w] buffer, reused while n stays the same
        self.accel: np.ndarray = np.zeros(0)

    def equilibrium_gap(self, speed: float | np.ndarray) -> float | np.ndarray:
        """d* = v·τ* + δ* (m) at ``speed`` (m/s): the class's own (arrays work too)."""
        return self.vehicle_class.equilibrium_gap(speed)

    def current_accel(self, state: FollowerState) -> np.ndarray:
        """Acceleration (m/s²) at ``state``: without lag the algebraic clip(u), with lag the state's own a."""
        vc = self.vehicle_class
        if vc.actuator_lag > 0:
            return np.asarray(state.accel, dtype=float).copy()
        _, _, c_u, d_u = closed_loop_matrices(vc)
        u = c_u[0] * state.gap + c_u[1] * state.leader_speed + c_u[2] * state.speed + d_u[1]
        return self._limit(u, state.speed)

    def reset(self, state: FollowerState) -> None:
        self._rng = np.random.default_rng(self.seed)
        self.accel = self.current_accel(state)

    def _limit(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        a = np.clip(u, self.vehicle_class.a_min, self.vehicle_class.a_max)
        return np.where((v <= 0.0) & (a < 0.0), 0.0, a)

    def _bias(self, n: int) -> np.ndarray:
        """Noise term of u: k_s·ε_gap − k_s·τ·ε_v + k_v·(ε_vL − ε_v) (m/s²; scaled by 1/(1−k_a) in the map)."""
        vc = self.vehicle_class
        e_gap = self._rng.normal(0.0, vc.noise_gap, n) if vc.noise_gap > 0 else np.zeros(n)
        if vc.noise_speed > 0:
            e_v = self._rng.normal(0.0, vc.noise_speed, n)
            e_lead = self._rng.normal(0.0, vc.noise_speed, n)
        else:
            e_v = e_lead = np.zeros(n)
        return vc.k_s * e_gap - vc.k_s * vc.tau * e_v + vc.k_v * (e_lead - e_v)

    def _discretisation(self, dt: float) -> _Discretisation:
        d = self._discretisations.get(dt)
        if d is None:
            d = self._discretisations[dt] = _discretise(self.vehicle_class, float(dt))
        return d

    def command(self, state: FollowerState, dt: float) -> np.ndarray:
        d = self._discretisation(dt)
        k = d.n_state
        z = self._z
        if z is None or z.shape[1] != state.speed.shape[0]:
            z = self._z = np.zeros((k + 3, state.speed.shape[0]))
            z[k + 1] = 1.0
        z[0] = state.gap
        z[1] = state.leader_speed
        z[2] = state.speed
        if k == 4:
            z[3] = state.accel
        z[k] = state.leader_accel
        if self._noisy:
            z[k + 2] = self._bias(z.shape[1])
        out = d.matrix @ z
        speed, accel = out[2], out[k]
        checks = out[k + 1:]
        if checks.min() < 0.0:  # some follower saturates or stops (or its leader does) within the step
            sat = checks.min(axis=0) < 0.0
            v_sat, a_sat = self._rk4(z[:, sat], d.substeps, dt, k == 4)
            speed[sat] = v_sat
            accel[sat] = a_sat
        self.accel = accel
        return speed

    def _rk4(self, z: np.ndarray, substeps: int, dt: float, lag: bool) -> tuple[np.ndarray, np.ndarray]:
        """Integrate the clipped law for the saturating subset; returns (v, a) at the end.

        Up to :data:`SCALAR_RK4_MAX` followers, one at a time on Python floats (:meth:`_rk4_one`:
        the same operations in the same order, so the same numbers): a substep on a handful of
        followers is ~100 numpy calls, each costing more than its arithmetic."""
        if z.shape[1] <= SCALAR_RK4_MAX:
            k = 4 if lag else 3
            ends = [self._rk4_one(*col, substeps, dt, lag) for col in
                    zip(z[0].tolist(), z[1].tolist(), z[2].tolist(), z[3].tolist() if lag else [0.0] * z.shape[1],
                        z[k].tolist(), z[k + 2].tolist())]
            return np.array([e[0] for e in ends]), np.array([e[1] for e in ends])
        vc = self.vehicle_class
        ks, kv, ka = vc.K
        k = 4 if lag else 3
        g, vl, v = z[0].copy(), z[1].copy(), z[2].copy()
        a = z[3].copy() if lag else None
        # a leader cannot reverse: limit its predicted deceleration to stopping within the step
        al, bias = np.maximum(z[k], -z[1] / dt), z[k + 2]
        c = 1.0 / (1.0 - ka)

        def s(g, vl, v):  # k_s·Δd + k_v·Δv + bias
            return ks * (g - vc.tau * v - vc.delta) + kv * (vl - v) + bias

        def rhs(g, vl, v, a):
            if lag:
                da = (np.clip(s(g, vl, v) + ka * a, vc.a_min, vc.a_max) - a) / vc.actuator_lag
                acc = np.where((v <= 0.0) & (a < 0.0), 0.0, a)
                return vl - v, acc, da
            return vl - v, self._limit(c * s(g, vl, v), v), None

        h = dt / substeps
        for _ in range(substeps):
            # vl is affine in time (a_leader held): advance it exactly, RK4 for the rest
            dg1, dv1, da1 = rhs(g, vl, v, a)
            vl_m, vl_e = vl + al * h / 2, vl + al * h
            dg2, dv2, da2 = rhs(g + h / 2 * dg1, vl_m, v + h / 2 * dv1, a + h / 2 * da1 if lag else None)
            dg3, dv3, da3 = rhs(g + h / 2 * dg2, vl_m, v + h / 2 * dv2, a + h / 2 * da2 if lag else None)
            dg4, dv4, da4 = rhs(g + h * dg3, vl_e, v + h * dv3, a + h * da3 if lag else None)
            g = g + h / 6 * (dg1 + 2 * dg2 + 2 * dg3 + dg4)
            v = np.maximum(v + h / 6 * (dv1 + 2 * dv2 + 2 * dv3 + dv4), 0.0)
            if lag:
                a = a + h / 6 * (da1 + 2 * da2 + 2 * da3 + da4)
            vl = vl_e
        if lag:
            return v, np.where((v <= 0.0) & (a < 0.0), 0.0, a)
        return v, self._limit(c * s(g, vl, v), v)

    def _rk4_one(self, g: float, vl: float, v: float, a: float, al: float, bias: float, substeps: int, dt: float,
                 lag: bool) -> tuple[float, float]:
        """:meth:`_rk4` for one follower on floats, operation for operation: np.maximum(x, y) is
        ``x if x > y else y`` (y on a tie, as numpy: the sign of a zero), np.clip and np.where are
        conditionals."""
        vc = self.vehicle_class
        ks, kv, ka = vc.K
        tau, delta, a_min, a_max, t_lag = vc.tau, vc.delta, vc.a_min, vc.a_max, vc.actuator_lag
        lowest = -vl / dt
        al = al if al > lowest else lowest
        c = 1.0 / (1.0 - ka)
        h = dt / substeps

        def rhs(g, vl, v, a):
            s = ks * (g - tau * v - delta) + kv * (vl - v) + bias
            if lag:
                u = s + ka * a
                da = ((a_min if u < a_min else a_max if u > a_max else u) - a) / t_lag
                return vl - v, 0.0 if (v <= 0.0 and a < 0.0) else a, da
            u = c * s
            acc = a_min if u < a_min else a_max if u > a_max else u
            return vl - v, 0.0 if (v <= 0.0 and acc < 0.0) else acc, 0.0

        for _ in range(substeps):
            dg1, dv1, da1 = rhs(g, vl, v, a)
            vl_m, vl_e = vl + al * h / 2, vl + al * h
            dg2, dv2, da2 = rhs(g + h / 2 * dg1, vl_m, v + h / 2 * dv1, a + h / 2 * da1)
            dg3, dv3, da3 = rhs(g + h / 2 * dg2, vl_m, v + h / 2 * dv2, a + h / 2 * da2)
            dg4, dv4, da4 = rhs(g + h * dg3, vl_e, v + h * dv3, a + h * da3)
            g = g + h / 6 * (dg1 + 2 * dg2 + 2 * dg3 + dg4)
            v = v + h / 6 * (dv1 + 2 * dv2 + 2 * dv3 + dv4)
            v = v if v > 0.0 else 0.0
            if lag:
                a = a + h / 6 * (da1 + 2 * da2 + 2 * da3 + da4)
            vl = vl_e
        if lag:
            return v, 0.0 if (v <= 0.0 and a < 0.0) else a
        u = c * (ks * (g - tau * v - delta) + kv * (vl - v) + bias)
        acc = a_min if u < a_min else a_max if u > a_max else u
        return v, 0.0 if (v <= 0.0 and acc < 0.0) else acc

    def bind(self, gap: np.ndarray, speed: np.ndarray, accel: np.ndarray, dt: float) -> Callable[[int], None]:
        """``command`` on the engine's record arrays in place: the engine's hot path.

        ``gap`` (T, n), ``speed`` and ``accel`` (T, n+1; column 0 the vehicle ahead of the
        first follower) are C-contiguous records of a platoon this controller drives
        entirely. ``advance(k)`` reads row k and writes columns 1.. of row k+1 of ``speed``
        and ``accel`` (and points ``self.accel`` at the latter): bit for bit what
        ``command(FollowerState(row k), dt)`` returns, drawing the same noise. At small n
        every numpy call costs ~0.3-2 µs whatever its size, so it saves calls (measured at
        n = 10, per step: 3.1 vs 7.5 µs for FollowerState + command + the engine's copies):
        no FollowerState (~2 µs); three strided-view copies fill z instead of five row
        copies; ``np.dot`` into a preallocated block, out positional (~0.6 vs ~2.1 µs for
        ``@``); the saturation test as ``checks[checks.argmin()] < 0`` on a 1-d view of
        the check rows (~0.5 µs vs ~1.7 for the 2-d ``min()``; argmin skips the ufunc
        reduction machinery, and finds a NaN first just as min propagates it).
        """
        d = self._discretisation(dt)
        k, lag = d.n_state, d.n_state == 4
        steps, n = gap.shape
        if speed.shape != (steps, n + 1) or accel.shape != speed.shape:
            raise ValueError(f"bind: speed/accel must be {(steps, n + 1)} for a gap record of {gap.shape}, "
                             f"got {speed.shape}, {accel.shape}")
        if not (gap.flags.c_contiguous and speed.flags.c_contiguous and accel.flags.c_contiguous):
            raise ValueError("bind: the record arrays must be C-contiguous (strided views are built on them)")
        # Only the rows command() reads: v(dt), a(dt), then the checks. Dropping/reordering
        # rows of the map leaves every remaining entry of the product the same dot product.
        matrix = np.ascontiguousarray(np.vstack([d.matrix[2], d.matrix[k], d.matrix[k + 1:]]))
        z = np.zeros((k + 3, n))  # [gap; v_leader; v; (a); a_leader; 1; bias]
        z[k + 1] = 1.0
        out = np.empty((matrix.shape[0], n))
        v_end, a_end, check_rows = out[0], out[1], out[2:]
        checks = check_rows.reshape(-1)  # a view: out is contiguous
        row, col = speed.strides
        # speed_pairs[k] = [speed[k, :-1]; speed[k, 1:]] = [v_leader; v]: one copy fills z[1:3]
        speed_pairs = as_strided(speed, shape=(steps, 2, n), strides=(row, col, col), writeable=False)
        if lag:  # accel_pairs[k] = [accel[k, 1:]; accel[k, :-1]] = [a; a_leader] (a negative row stride)
            accel_pairs = as_strided(accel[:, 1:], shape=(steps, 2, n), strides=(row, -col, col), writeable=False)
        else:
            leader_accel = accel[:, :-1]
        speed_out, accel_out = speed[:, 1:], accel[:, 1:]
        dot, rk4, substeps = np.dot, self._rk4, d.substeps
        bias = self._bias if self._noisy else None
        pairs, accel_rows = z[1:3], z[3:5]

        def advance(step: int) -> None:
            z[0] = gap[step]
            pairs[...] = speed_pairs[step]
            if lag:
                accel_rows[...] = accel_pairs[step]
            else:
                z[3] = leader_accel[step]
            if bias is not None:
                z[k + 2] = bias(n)
            dot(matrix, z, out)
            if checks[checks.argmin()] < 0.0:  # some follower saturates or stops (or its leader does) within the step
                sat = check_rows.min(axis=0) < 0.0
                v_sat, a_sat = rk4(z[:, sat], substeps, dt, lag)
                v_end[sat] = v_sat
                a_end[sat] = a_sat
            speed_out[step + 1] = v_end
            self.accel = accel_row = accel_out[step + 1]
            accel_row[...] = a_end

        return advance
