"""The shipped experiment configs: what the paper's experiments need, checked without SUMO."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import SCENARIOS

from sim.config.experiment import load_config
from sim.sumo.profiles import leader_accels, leader_speeds

EXP1 = SCENARIOS / "exp1_knowledge_sharing.toml"
EXP2 = SCENARIOS / "exp2_heterogeneity.toml"


def follower_gain(k_s: float, k_v: float, k_a: float, tau: float, omega: np.ndarray) -> np.ndarray:
    """|G(jω)|, G(s) = (k_v s + k_s) / ((1 − k_a) s² + (k_v + k_s τ) s + k_s): leader speed → follower speed."""
    s = 1j * omega
    return np.abs((k_v * s + k_s) / ((1 - k_a) * s**2 + (k_v + k_s * tau) * s + k_s))


def test_exp1_has_three_vehicles_each_on_its_own_197_row_scenario():
    cfg = load_config(EXP1)
    assert list(cfg.vehicles) == ["v1_cruise", "v2_decel", "v3_accel"]
    assert len(cfg.classes) == 1 and cfg.test == ("oscillation",)
    for name, v in cfg.vehicles.items():
        (scenario,) = v.train
        assert name.endswith(scenario)
        assert leader_speeds(cfg.profiles[scenario], cfg.step_length).size == 197


def test_exp1_class_is_string_stable():
    vc = next(iter(load_config(EXP1).classes.values()))
    k_s, k_v, k_a = vc.K
    assert k_s * vc.tau**2 + 2 * k_v * vc.tau >= 2 * (1 - k_a)
    omega = np.logspace(-3, 2, 20000)
    assert follower_gain(k_s, k_v, k_a, vc.tau, omega).max() <= 1.0 + 1e-12
    # the criterion is sharp: halving k_v breaks it, and the gain then exceeds 1 somewhere
    assert k_s * vc.tau**2 + k_v * vc.tau < 2 * (1 - k_a)
    assert follower_gain(k_s, k_v / 2, k_a, vc.tau, omega).max() > 1.0


def test_exp1_test_wave_has_the_training_speeds_and_rates():
    cfg = load_config(EXP1)
    dt = cfg.step_length
    wave = leader_speeds(cfg.profiles["oscillation"], dt)
    pieces = [leader_speeds(cfg.profiles[s], dt) for s in ("cruise", "decel", "accel")]
    assert wave.max() == max(p.max() for p in pieces) and wave.min() == min(p.min() for p in pieces)
    rates = lambda v: sorted({round(a, 6) for a in leader_accels(v, dt)})  # noqa: E731
    assert rates(wave) == sorted(set(rates(pieces[1])) | set(rates(pieces[2])))
    # cruise -> decel -> low -> accel -> cruise: the acceleration sign goes 0, -, 0, +, 0
    signs = np.sign(np.round(leader_accels(wave, dt), 9))
    assert [int(s) for s in signs[np.r_[True, signs[1:] != signs[:-1]]]] == [0, -1, 0, 1, 0]


def test_exp2_classes_are_the_papers():
    cfg = load_config(EXP2)
    agg, pas = cfg.classes["aggressive"], cfg.classes["passive"]
    assert (agg.K, agg.tau, agg.delta) == ((0.01, 10.0, -0.01), 0.5, 5.0)
    assert (pas.K, pas.tau, pas.delta) == ((10.0, 0.01, -0.01), 2.5, 7.0)
    assert all(v.train == ("oscillation",) for v in cfg.vehicles.values())
    assert cfg.test == ("oscillation", "oscillation_holdout")


def test_exp2_holdout_differs_in_speeds_and_rates():
    cfg = load_config(EXP2)
    a, b = cfg.profiles["oscillation"], cfg.profiles["oscillation_holdout"]
    for key in ("speed_high", "speed_low", "decel_rate", "accel_rate"):
        assert a.get(key) != b.get(key), key


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")) + sorted(SCENARIOS.glob("smoke/*.toml")),
                         ids=lambda p: p.stem)
def test_every_shipped_config_loads_and_builds_its_profiles(path):
    cfg = load_config(path)
    for spec in cfg.profiles.values():
        v = leader_speeds(spec, cfg.step_length)
        assert v.min() >= 0 and np.isfinite(v).all()
