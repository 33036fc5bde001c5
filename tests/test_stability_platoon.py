"""Empirical string stability: platoons of Linear-ACC followers in real SUMO (libsumo)."""
from __future__ import annotations

import numpy as np
import pytest

from sim.config.experiment import VehicleClass
from sim.sumo.controllers import LinearACC
from sim.sumo.engine import Follower, simulate
from sim.stability import class_stability, empirical_string_stability, leader_to_follower_tf, padded_leader

DT = 0.1


def oscillation(high: float = 15.0, low: float = 10.0) -> np.ndarray:
    """Cruise, 1 m/s² down to ``low``, hold, 1 m/s² back up, cruise (m/s at 10 Hz)."""
    t = np.arange(0.0, 30.0, DT)
    return np.interp(t, [0, 5, 5 + high - low, 10 + high - low, 10 + 2 * (high - low), 30], [high, high, low, low, high, high])


def vclass(name, K, tau, delta=5.0, lag=0.0):
    return VehicleClass(name=name, K=K, tau=tau, delta=delta, a_min=-4.0, a_max=2.5, actuator_lag=lag)


AMPLIFYING = vclass("amplifying", (1.0, 0.1, 0.0), 0.5)          # k_s τ² + 2 k_v τ = 0.35 < 2
AGGRESSIVE = vclass("aggressive", (0.01, 10.0, -0.01), 0.5)      # paper Exp 2
PASSIVE = vclass("passive", (10.0, 0.01, -0.01), 2.5, delta=7.0)  # paper Exp 2


def test_platoon_check_flags_a_class_known_to_amplify():
    leader, start = padded_leader(oscillation(), DT, settle=5.0, tail=40.0)
    result = empirical_string_stability(leader, LinearACC(AMPLIFYING), step_length=DT, measure_from=start)
    assert not class_stability(AMPLIFYING).string_stable
    assert result.leader_amplitude == pytest.approx(5.0)
    assert len(result.amplitudes) == 8
    assert result.amplitude_ratio > 1.5 and not result.string_stable
    assert 1 <= result.collided <= 8 and result.collisions >= result.collided
    # the disturbance grows down the platoon
    assert result.amplitudes[-1] > result.amplitudes[3] > result.amplitudes[0]


@pytest.mark.parametrize("vc", [AGGRESSIVE, PASSIVE], ids=lambda c: c.name)
def test_platoon_check_passes_the_paper_classes(vc):
    leader, start = padded_leader(oscillation(), DT, settle=5.0, tail=40.0)
    result = empirical_string_stability(leader, LinearACC(vc), step_length=DT, measure_from=start)
    assert class_stability(vc).string_stable
    assert result.string_stable and result.collisions == 0 and result.collided == 0
    assert result.amplitude_ratio <= 1.0
    assert result.min_gap > 0


@pytest.mark.parametrize("vc", [
    vclass("lagged", (0.2, 0.6, -0.01), 1.2, lag=0.5),
    vclass("acc", (0.2, 0.6, -0.01), 1.2),
    AMPLIFYING,
], ids=lambda c: c.name)
def test_sinusoid_gain_through_sumo_equals_analytic_magnitude(vc):
    """A small leader sinusoid at the class's peak frequency: the steady-state follower
    amplitude in SUMO is |G(jω)| times the leader's (the linearisation matches LinearACC)."""
    omega = class_stability(vc).peak_frequency
    t = np.arange(0.0, 10 * 2 * np.pi / omega, DT)
    leader = 15.0 + 0.2 * np.sin(omega * t)
    traj = simulate(leader, [Follower("f", LinearACC(vc))], step_length=DT)
    tail = t >= t[-1] - 2 * 2 * np.pi / omega  # last two periods, transient long gone
    measured = np.ptp(traj.speed[tail, 0]) / np.ptp(leader[tail])
    expected = abs(leader_to_follower_tf(*vc.K, vc.tau, vc.actuator_lag)(1j * omega))
    assert measured == pytest.approx(expected, rel=0.01)


def test_padded_leader_adds_cruise_before_and_after():
    v = oscillation()
    padded, start = padded_leader(v, DT, settle=2.0, tail=3.0)
    assert start == 20 and padded.size == v.size + 50
    np.testing.assert_array_equal(padded[start:start + v.size], v)
    assert (padded[:start] == v[0]).all() and (padded[start + v.size:] == v[-1]).all()


def test_platoon_check_rejects_a_start_outside_the_profile():
    with pytest.raises(ValueError, match="measure_from"):
        empirical_string_stability(oscillation(), LinearACC(PASSIVE), step_length=DT, measure_from=10_000)
