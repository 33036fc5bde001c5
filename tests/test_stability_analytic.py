"""Analytic string stability of Eq. 1-2: peak gain against closed forms."""
from __future__ import annotations

import numpy as np
import pytest

from sim.stability import analytic_stability, leader_to_follower_ss, leader_to_follower_tf, peak_gain


def hand_magnitude(k_s: float, k_v: float, tau: float, omega: np.ndarray) -> np.ndarray:
    """|G(jω)| of G(s) = (k_v s + k_s) / (s² + (k_v + k_s τ) s + k_s), written out by hand."""
    num = k_s**2 + (k_v * omega) ** 2
    den = (k_s - omega**2) ** 2 + ((k_v + k_s * tau) * omega) ** 2
    return np.sqrt(num / den)


# (k_s, k_v, tau): both sides of k_s·τ² + 2·k_v·τ = 2, including close to it.
CLASSES = [
    (0.01, 10.0, 0.5),   # paper aggressive (without k_a): 10.0025
    (10.0, 0.01, 2.5),   # paper passive (without k_a): 62.55
    (1.0, 0.1, 0.5),     # 0.35, amplifies
    (0.2, 0.6, 1.2),     # 1.728, amplifies slightly
    (1.0, 0.45, 1.0),    # 1.9, just below
    (1.0, 0.55, 1.0),    # 2.1, just above
    (0.5, 0.2, 2.0),     # 2.8
    (2.0, 0.05, 0.8),    # 1.36
]


@pytest.mark.parametrize("k_s,k_v,tau", CLASSES)
def test_verdict_matches_closed_form_condition(k_s, k_v, tau):
    result = analytic_stability(k_s, k_v, 0.0, tau, 0.0)
    expected = k_s * tau**2 + 2 * k_v * tau >= 2
    assert result.string_stable == expected
    if expected:
        assert result.peak_gain == pytest.approx(1.0, abs=1e-9)
    else:
        assert result.peak_gain > 1.0 + 1e-4
        assert result.peak_frequency > 0


@pytest.mark.parametrize("k_s,k_v,tau", CLASSES)
def test_peak_gain_equals_max_of_hand_magnitude(k_s, k_v, tau):
    omega = np.concatenate([[0.0], np.logspace(-4, 3, 400_000)])
    by_hand = hand_magnitude(k_s, k_v, tau, omega)
    tf = leader_to_follower_tf(k_s, k_v, 0.0, tau, 0.0)
    np.testing.assert_allclose(np.abs(tf(1j * omega[::1000])), by_hand[::1000], rtol=1e-10)
    gain, at = peak_gain(tf)
    # the exact peak is never below any sample and the densest sample comes within 1e-6
    assert gain >= by_hand.max() - 1e-12
    assert gain == pytest.approx(by_hand.max(), rel=1e-6)
    if at > 0:
        assert hand_magnitude(k_s, k_v, tau, np.array([at]))[0] == pytest.approx(gain, rel=1e-12)


def test_unstable_peak_matches_derivative_root_by_hand():
    """For K=[1, 0.1, 0], τ*=0.5 the peak of |G|² = (1 + 0.01x)/((1 − x)² + 0.36x) solves a quadratic."""
    k_s, k_v, tau = 1.0, 0.1, 0.5
    # d/dx of N/D = 0 with N = 1 + 0.01x, D = x² − 1.64x + 1: 0.01·D − N·(2x − 1.64) = 0
    roots = np.roots([0.01 - 0.02, -0.0164 - 2.0 + 0.0164, 0.01 + 1.64])
    x_star = float(max(r.real for r in roots if r.real > 0))
    expected = float(np.sqrt((1 + 0.01 * x_star) / (x_star**2 - 1.64 * x_star + 1)))
    result = analytic_stability(k_s, k_v, 0.0, tau, 0.0)
    assert result.peak_gain == pytest.approx(expected, rel=1e-10)
    assert result.peak_frequency == pytest.approx(np.sqrt(x_star), rel=1e-8)


def test_negative_k_a_without_lag_scales_gains_by_one_over_one_minus_k_a():
    k_s, k_v, k_a, tau = 1.0, 0.55, -0.1, 1.0
    # a = (k_s Δd + k_v Δv)/(1 − k_a): same as gains k/1.1, which give 1/1.1 + 1.1/1.1 ≈ 1.909 < 2
    scaled = analytic_stability(k_s / (1 - k_a), k_v / (1 - k_a), 0.0, tau, 0.0)
    result = analytic_stability(k_s, k_v, k_a, tau, 0.0)
    assert result.peak_gain == pytest.approx(scaled.peak_gain, rel=1e-12)
    assert not result.string_stable
    assert analytic_stability(k_s, k_v, 0.0, tau, 0.0).string_stable


@pytest.mark.parametrize("k_s,k_v,k_a,tau,lag", [(1.0, 0.1, 0.0, 0.5, 0.0), (10.0, 0.01, -0.01, 2.5, 0.0),
                                                  (0.2, 0.6, -0.01, 1.2, 0.4), (1.0, 0.6, 0.2, 1.0, 0.5)])
def test_transfer_function_matches_state_space_model(k_s, k_v, k_a, tau, lag):
    ss = leader_to_follower_ss(k_s, k_v, k_a, tau, lag)
    tf = leader_to_follower_tf(k_s, k_v, k_a, tau, lag)
    s = 1j * np.logspace(-3, 2, 50)
    np.testing.assert_allclose(np.squeeze(ss(s)), tf(s), rtol=1e-9)
    assert np.squeeze(tf.dcgain()) == pytest.approx(1.0)


def test_actuator_lag_against_frequency_grid_and_destabilises():
    k_s, k_v, tau = 1.0, 0.6, 1.0   # 2.2 ≥ 2: stable without lag
    assert analytic_stability(k_s, k_v, 0.0, tau, 0.0).string_stable
    lagged = analytic_stability(k_s, k_v, 0.0, tau, 0.5)
    tf = leader_to_follower_tf(k_s, k_v, 0.0, tau, 0.5)
    assert tf.den_array[0, 0].size == 4  # third order with the lag state
    omega = np.concatenate([[0.0], np.logspace(-4, 3, 200_000)])
    grid_max = float(np.abs(tf(1j * omega)).max())
    assert lagged.peak_gain == pytest.approx(grid_max, rel=1e-6)
    assert lagged.peak_gain > 1.01 and not lagged.string_stable


def test_unstable_closed_loop_is_reported_not_string_stable():
    # den 3s³ + s² + 25.01s + 10 fails Routh-Hurwitz (1·25.01 < 3·10): right-half-plane poles
    result = analytic_stability(10.0, 0.01, 0.0, 2.5, 3.0)
    assert any(p.real >= 0 for p in result.poles)
    assert result.peak_gain == np.inf and not result.string_stable


@pytest.mark.parametrize("kwargs,word", [
    (dict(k_s=0.0, k_v=1.0, k_a=0.0, tau=1.0), "k_s"),
    (dict(k_s=1.0, k_v=1.0, k_a=0.0, tau=1.0, actuator_lag=-0.1), "actuator_lag"),
    (dict(k_s=1.0, k_v=1.0, k_a=1.0, tau=1.0), "k_a"),
])
def test_bad_parameters_name_the_parameter(kwargs, word):
    with pytest.raises(ValueError, match=word):
        analytic_stability(**kwargs)


@pytest.mark.parametrize("k_a", [-0.2, -0.01, 0.3])
@pytest.mark.parametrize("margin", [-0.05, 0.05])
def test_boundary_with_k_a_is_two_times_one_minus_k_a(k_a, margin):
    """Without lag a = (k_s Δd + k_v Δv)/(1 − k_a): string-stable iff k_s τ² + 2 k_v τ ≥ 2(1 − k_a)."""
    k_s, tau = 0.8, 1.0
    k_v = (2 * (1 - k_a) * (1 + margin) - k_s * tau**2) / (2 * tau)  # lands `margin` off the boundary
    assert analytic_stability(k_s, k_v, k_a, tau, 0.0).string_stable == (margin > 0)


def test_a_law_with_k_v_at_its_bound_is_analysed_without_a_scipy_warning():
    """k_v ≈ 0 (a calibrated fit at its lower bound) leaves a near-zero leading numerator coefficient,
    which scipy's tf2zpk warns about while it finds the poles; the poles do not depend on it."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = analytic_stability(0.3, 1e-16, 0.0, 1.5, 0.2)
    ref = analytic_stability(0.3, 0.0, 0.0, 1.5, 0.2)
    assert result.string_stable == ref.string_stable
    assert result.peak_gain == pytest.approx(ref.peak_gain, rel=1e-12)
