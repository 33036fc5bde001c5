"""String stability of the linear ACC law (Eq. 1-2), analytic and empirical.

Analytic part. Around any equilibrium (constant speed, gap = v·τ* + δ*) the law is linear,
so the clipping to [a_min, a_max] and the sensor noise drop out. With the follower's
position gap ``d``, speed ``v`` and acceleration ``a`` and the leader speed ``v_L`` as input:

    d' = v_L − v,    v' = a,
    u  = k_s·(d − τ*·v − δ*) + k_v·(v_L − v) + k_a·a          (Eq. 1-2)
    τ_a·a' = u − a                       (first-order actuator lag, τ_a > 0)
    a  = (k_s·Δd + k_v·Δv) / (1 − k_a)   (no lag: a = u solved for a)

The transfer function G(s) = V(s)/V_L(s) is built with python-control, both as a
state-space model and as a transfer function (a test checks they agree):

    G(s) = (k_v·s + k_s) / (τ_a·s³ + (1 − k_a)·s² + (k_v + k_s·τ*)·s + k_s).

With τ_a = k_a = 0 it is the classic
constant-time-gap result

    G(s) = (k_v·s + k_s) / (s² + (k_v + k_s·τ*)·s + k_s),

and |G(jω)| ≤ 1 for every ω  ⇔  k_s·τ*² + 2·k_v·τ* ≥ 2. The class is string-stable when
the peak gain max_ω |G(jω)| ≤ 1 (G(0) = 1 always, so the peak is never below 1).

The peak gain is computed exactly rather than on a frequency grid: |G(jω)|² = P(x)/Q(x)
with x = ω² and P, Q polynomials, so the maximum over x ≥ 0 is at x = 0, at a real
positive root of P'Q − PQ' or as x → ∞. This avoids slycot (``control.linfnorm`` needs
it and it is not a dependency) and a grid that could miss a narrow resonance.

Empirical part: ``empirical_string_stability`` runs a platoon of 8 followers of one
controller behind a leader manoeuvre through the engine (``sim.sumo.engine.simulate``, real
SUMO, with the clipping, sampling and any nonlinearity of the controller) and compares the
speed-deviation amplitude of the last follower with the leader's. A ratio above 1 means
the platoon amplifies the disturbance. It is the check that applies to a learned model,
which has no transfer function.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import control

# python-control and scipy.signal are imported where a system is built: together they cost
# ~1 s of CPU at import (matplotlib with them), which every process importing the pipeline
# paid, most of them never building one.

#: A peak gain up to 1 + STABLE_TOLERANCE counts as string-stable (round-off at ω → 0).
STABLE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class AnalyticStability:
    """Peak gain of the leader-speed → follower-speed transfer function of one class."""

    peak_gain: float        # max_ω |G(jω)|, dimensionless (inf if the closed loop is unstable)
    peak_frequency: float   # rad/s where the peak is reached (0 when the peak is G(0) = 1)
    string_stable: bool     # peak_gain ≤ 1 (+ STABLE_TOLERANCE) and the closed loop is stable
    poles: tuple[complex, ...]  # closed-loop poles (1/s)

    def as_dict(self) -> dict:
        return {
            "peak_gain": self.peak_gain,
            "peak_frequency": self.peak_frequency,
            "string_stable": self.string_stable,
        }


def leader_to_follower_ss(
    k_s: float, k_v: float, k_a: float, tau: float, actuator_lag: float = 0.0
) -> control.StateSpace:
    """State-space model from leader speed (m/s) to follower speed (m/s), deviations from equilibrium.

    States: gap deviation d (m), speed v (m/s) and, with actuator lag, acceleration a (m/s²).
    """
    if k_s <= 0:
        raise ValueError(f"k_s must be > 0 for an equilibrium gap to exist, got {k_s}")
    if actuator_lag < 0:
        raise ValueError(f"actuator_lag must be ≥ 0, got {actuator_lag}")
    if actuator_lag > 0:
        lag = actuator_lag
        a_matrix = [
            [0.0, -1.0, 0.0],
            [0.0, 0.0, 1.0],
            [k_s / lag, -(k_s * tau + k_v) / lag, (k_a - 1.0) / lag],
        ]
        b_matrix = [[1.0], [0.0], [k_v / lag]]
        c_matrix = [[0.0, 1.0, 0.0]]
    else:
        if k_a >= 1.0:
            raise ValueError(f"k_a must be < 1 without actuator lag (a = u/(1 − k_a)), got {k_a}")
        scale = 1.0 / (1.0 - k_a)
        a_matrix = [[0.0, -1.0], [k_s * scale, -(k_s * tau + k_v) * scale]]
        b_matrix = [[1.0], [k_v * scale]]
        c_matrix = [[0.0, 1.0]]
    import control

    return control.ss(a_matrix, b_matrix, c_matrix, [[0.0]])


def leader_to_follower_tf(
    k_s: float, k_v: float, k_a: float, tau: float, actuator_lag: float = 0.0
) -> control.TransferFunction:
    """G(s) = V(s)/V_L(s) = (k_v·s + k_s) / (τ_a·s³ + (1 − k_a)·s² + (k_v + k_s·τ*)·s + k_s).

    Eliminating d and a from the state equations of ``leader_to_follower_ss`` by hand gives
    this form (τ_a = 0 without lag); it is built from its coefficients rather than with
    ``control.ss2tf``, which leaves round-off in the leading numerator coefficients. A test
    checks it against the state-space model.
    """
    leader_to_follower_ss(k_s, k_v, k_a, tau, actuator_lag)  # same parameter checks
    den = [1.0 - k_a, k_v + k_s * tau, k_s]
    if actuator_lag > 0:
        den = [actuator_lag] + den
    import control

    return control.tf([k_v, k_s], den)


def _squared_magnitude_poly(coeffs_s: np.ndarray) -> np.polynomial.Polynomial:
    """|p(jω)|² as a polynomial in x = ω², from p's coefficients in s (highest power first)."""
    p = np.polynomial.Polynomial(np.asarray(coeffs_s, dtype=float)[::-1])
    p_minus = np.polynomial.Polynomial(p.coef * (-1.0) ** np.arange(p.coef.size))
    even = (p * p_minus).coef[::2]  # p(s)p(−s) is even in s; s² = −x
    return np.polynomial.Polynomial(even * (-1.0) ** np.arange(even.size))


def peak_gain(tf: control.TransferFunction) -> tuple[float, float]:
    """Exact max_ω≥0 |G(jω)| and the ω (rad/s) reaching it, for a stable SISO G."""
    num = np.atleast_1d(np.squeeze(tf.num_array[0, 0]))
    den = np.atleast_1d(np.squeeze(tf.den_array[0, 0]))
    p = _squared_magnitude_poly(num)
    q = _squared_magnitude_poly(den)
    critical = (p.deriv() * q - p * q.deriv()).roots()
    candidates = [0.0] + [float(r.real) for r in critical if abs(r.imag) <= 1e-9 * max(1.0, abs(r)) and r.real > 0]
    gains = [float(np.sqrt(p(x) / q(x))) for x in candidates]
    best = int(np.argmax(gains))
    peak, omega = gains[best], float(np.sqrt(candidates[best]))
    # x → ∞: |G| tends to the ratio of leading coefficients if the degrees match, else 0.
    if p.degree() >= q.degree():
        at_infinity = float(np.sqrt(abs(p.coef[-1] / q.coef[-1]))) if p.degree() == q.degree() else np.inf
        if at_infinity > peak:
            peak, omega = at_infinity, np.inf
    return peak, omega


def analytic_stability(k_s: float, k_v: float, k_a: float, tau: float, actuator_lag: float = 0.0) -> AnalyticStability:
    """Peak gain and string-stability verdict of one Eq. 1-2 class (gains in SI units)."""
    from scipy.signal import BadCoefficients

    tf = leader_to_follower_tf(k_s, k_v, k_a, tau, actuator_lag)
    with warnings.catch_warnings():
        # tf.poles() goes through scipy's tf2zpk, which also normalizes the numerator and warns
        # when its leading k_v is ~0 (a fit at its bound): nothing the poles depend on
        warnings.simplefilter("ignore", BadCoefficients)
        poles = tuple(complex(p) for p in tf.poles())
    if any(p.real >= 0 for p in poles):
        return AnalyticStability(np.inf, np.nan, False, poles)
    gain, omega = peak_gain(tf)
    return AnalyticStability(gain, omega, gain <= 1.0 + STABLE_TOLERANCE, poles)


def class_stability(vehicle_class) -> AnalyticStability:
    """``analytic_stability`` of a class config (any object with ``K``, ``tau``, ``actuator_lag``)."""
    k_s, k_v, k_a = (float(k) for k in vehicle_class.K)
    return analytic_stability(k_s, k_v, k_a, float(vehicle_class.tau), float(getattr(vehicle_class, "actuator_lag", 0.0)))


# ---------------------------------------------------------------------------------------
# Empirical check: a platoon through the engine
# ---------------------------------------------------------------------------------------

#: Followers in the empirical platoon.
PLATOON_SIZE = 8
#: A last/leader amplitude ratio up to 1 + EMPIRICAL_TOLERANCE counts as not amplifying.
#: A finite platoon driven at 0.1 s with the leader's acceleration held over each step
#: measures a neutral class (peak gain exactly 1 at ω → 0) within a fraction of a percent
#: of 1; the tolerance keeps such classes from flipping on round-off and sampling.
EMPIRICAL_TOLERANCE = 0.01


@dataclass(frozen=True)
class EmpiricalStability:
    """Speed-deviation amplitudes along a platoon behind one leader manoeuvre.

    The amplitude of a vehicle is max_t |v(t) − v(t₀)| over t ≥ t₀, the start of the
    manoeuvre (after the settling cruise); ``amplitude_ratio`` = last follower / leader.
    """

    amplitude_ratio: float
    leader_amplitude: float            # m/s
    amplitudes: tuple[float, ...]      # m/s, followers in platoon order
    string_stable: bool                # amplitude_ratio ≤ 1 + tolerance and no collision
    collisions: int                    # collision onsets SUMO reported in the platoon
    collided: int                      # followers that collided at least once
    min_gap: float                     # m, smallest bumper-to-bumper gap in the platoon

    def as_dict(self) -> dict:
        return {
            "amplitude_ratio": self.amplitude_ratio,
            "leader_amplitude": self.leader_amplitude,
            "amplitudes": list(self.amplitudes),
            "string_stable": self.string_stable,
            "collisions": self.collisions,
            "collided": self.collided,
            "min_gap": self.min_gap,
        }


def padded_leader(leader_speeds: np.ndarray, step_length: float, settle: float = 10.0, tail: float = 60.0) -> tuple[np.ndarray, int]:
    """The manoeuvre with a constant-speed cruise of ``settle`` s before and ``tail`` s after.

    The settling cruise lets a follower that does not start at its own equilibrium (a
    learned model) settle before the manoeuvre; the tail lets the last follower finish
    responding. Returns (speeds m/s, index of the manoeuvre's first sample).
    """
    v = np.asarray(leader_speeds, dtype=float)
    before = int(round(settle / step_length))
    after = int(round(tail / step_length))
    return np.concatenate([np.full(before, v[0]), v, np.full(after, v[-1])]), before


def empirical_string_stability(
    leader_speeds: np.ndarray,
    controller,
    *,
    step_length: float,
    followers: int = PLATOON_SIZE,
    initial_gap: float | None = None,
    measure_from: int = 0,
    seed: int = 0,
    tolerance: float = EMPIRICAL_TOLERANCE,
) -> EmpiricalStability:
    """Drive ``followers`` vehicles, all with ``controller`` (batched), behind the leader in SUMO.

    ``initial_gap`` (m): every follower's starting gap; None uses the controller's
    ``equilibrium_gap`` at the leader's first speed. ``measure_from``: index of t₀ (see
    :class:`EmpiricalStability`). Collisions are recorded, not raised.
    """
    from sim.sumo.engine import Follower, simulate  # the engine starts SUMO; analytic users need none of it

    if followers < 1:
        raise ValueError(f"a platoon needs at least 1 follower, got {followers}")
    v_leader = np.asarray(leader_speeds, dtype=float)
    _check_measure_from(measure_from, v_leader.size)  # before SUMO starts
    platoon = [Follower(f"p{i + 1}", controller, initial_gap=initial_gap) for i in range(followers)]
    traj = simulate(v_leader, platoon, step_length=step_length, seed=seed, on_collision="record")
    return platoon_stability(traj, measure_from, tolerance)


def _check_measure_from(measure_from: int, samples: int) -> None:
    if not 0 <= measure_from < samples - 1:
        raise ValueError(f"measure_from={measure_from} outside the {samples} leader samples")


def platoon_stability(traj, measure_from: int = 0, tolerance: float = EMPIRICAL_TOLERANCE) -> EmpiricalStability:
    """The verdict of :func:`empirical_string_stability` on a platoon's trajectory (a
    ``sim.sumo.trajectory.Trajectory``, e.g. one of many run side by side)."""
    _check_measure_from(measure_from, traj.leader_speed.size)
    lead = traj.leader_speed[measure_from:]
    leader_amplitude = float(np.max(np.abs(lead - lead[0])))
    if leader_amplitude <= 0:
        raise ValueError("the leader does not change speed after measure_from: no amplitude to compare")
    speed = traj.speed[measure_from:]
    amplitudes = np.max(np.abs(speed - speed[0]), axis=0)
    ratio = float(amplitudes[-1] / leader_amplitude)
    collisions = len(traj.collisions)
    return EmpiricalStability(
        amplitude_ratio=ratio,
        leader_amplitude=leader_amplitude,
        amplitudes=tuple(float(a) for a in amplitudes),
        string_stable=bool(ratio <= 1.0 + tolerance and collisions == 0),
        collisions=collisions,
        collided=len({c.vehicle for c in traj.collisions}),
        min_gap=float(traj.gap.min()),
    )
