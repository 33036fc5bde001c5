"""sim.recorded.calibration: the rollout equals the engine with LinearACC, calibration recovers the
parameters of SUMO-generated data, window scoring and crash counting on constructed cases."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import wave
from sim.datasets.trace import COLUMNS, Trace, as_trace
from sim.recorded import calibration as cal
from sim.config.experiment import VehicleClass
from sim.sumo.controllers import LinearACC
from sim.sumo.engine import Follower, simulate

DT = 0.1


def make_track(leader_speed, leader_accel, speed, accel, gap) -> Trace:
    """A trace of the five car-following columns on the DT grid."""
    return as_trace(dict(zip(COLUMNS, (leader_speed, leader_accel, speed, accel, gap))), step_length=DT)


def leader() -> np.ndarray:
    """Two different oscillations back to back (~116 s)."""
    return np.concatenate([wave(DT, high=20, low=8, rate=1.0, cruise=10, hold=10, tail=20),
                           wave(DT, high=20, low=12, rate=0.6, cruise=5, hold=5, tail=15)])


def sumo_track(vc: VehicleClass, speeds: np.ndarray | None = None) -> Trace:
    traj = simulate(leader() if speeds is None else speeds, [Follower("f", LinearACC(vc))], step_length=DT)
    return make_track(traj.leader_speed, traj.leader_accel, traj.speed[:, 0], traj.accel[:, 0], traj.gap[:, 0])


def klass(k_s, k_v, tau, delta, lag=0.0, k_a=0.0) -> VehicleClass:
    return VehicleClass("true", K=(k_s, k_v, k_a), tau=tau, delta=delta, a_min=cal.A_MIN, a_max=cal.A_MAX,
                        actuator_lag=lag)


@pytest.mark.parametrize("lag", [0.0, 0.45])
def test_rollout_equals_the_engine_with_linear_acc(lag):
    vc = klass(0.12, 0.45, 1.4, 5.0, lag=lag, k_a=-0.05)
    track = sumo_track(vc)
    batch = cal.padded_batch([track])
    for fn in (cal.rollout, cal.rollout_steps):
        speeds, gaps, saturated = fn(cal.params_of(vc)[None], batch, DT, lag > 0)
        assert saturated == 0
        np.testing.assert_allclose(speeds[:, 0, 0], track.speed, atol=1e-9)
        np.testing.assert_allclose(gaps[:, 0, 0], track.gap, atol=1e-8)
    s = cal.score(vc, [track], DT, window=60.0)
    assert s.speed_rmse < 1e-9 and s.gap_rmse < 1e-8 and s.crashes == 0 and s.rollouts == 2


@pytest.mark.parametrize("true, lag, fit_on", [
    (klass(0.08, 0.35, 1.7, 4.0), False, np.inf),
    (klass(0.25, 0.9, 0.9, 7.5, lag=0.3), True, np.inf),
    (klass(0.15, 0.6, 1.2, 3.0, lag=0.5, k_a=-0.2), True, 60.0),  # k_a is only seen through (k_s, k_v, τ_a)/(1 − k_a)
])
def test_calibration_recovers_known_parameters_of_sumo_data(true, lag, fit_on):
    track = sumo_track(true)
    c = cal.calibrate([track], DT, lag=lag, fit_on=fit_on, starts=2, candidates=16, seed=3)
    got, want = cal.params_of(c.vehicle_class), cal.effective(true)
    free = list(cal.FREE) + ([5] if lag else [])
    np.testing.assert_allclose(got[free], want[free], rtol=0.05)
    assert c.vehicle_class.k_a == 0.0 and c.speed_rmse < 1e-3 and len(c.start_costs) == 2
    # the calibrated class drives the engine like the true one
    again = sumo_track(c.vehicle_class)
    assert np.abs(again.speed - track.speed).max() < 0.01


def test_calibration_is_seeded():
    track = sumo_track(klass(0.1, 0.5, 1.5, 5.0)).window(0, 400)
    a = cal.calibrate([track], DT, starts=1, candidates=8, seed=5)
    b = cal.calibrate([track], DT, starts=1, candidates=8, seed=5)
    assert a.as_dict() == b.as_dict()


def constant_track(n: int, speed: float = 10.0, gap: float = 20.0) -> Trace:
    return make_track(np.full(n, speed), np.zeros(n), np.full(n, speed), np.zeros(n), np.full(n, gap))


@pytest.mark.parametrize("rows, cuts", [(1000, [600, 400]), (850, [850]), (1200, [600, 600]),
                                        (1500, [600, 600, 300]), (1490, [600, 890]), (200, [200])])
def test_windows_cover_every_sample_once(rows, cuts):
    ws = cal.windows([constant_track(rows)], 60.0, DT)
    assert [w.rows for w in ws] == cuts
    assert [w.rows for w in cal.windows([constant_track(rows)], np.inf, DT)] == [rows]


def test_window_rollouts_start_from_the_recorded_state_and_pool_their_errors():
    vc = klass(0.1, 0.5, 1.5, 5.0)
    truth = sumo_track(vc)
    drift = 0.05 * np.arange(truth.rows) * DT  # recorded spacing drifting against the speeds (m)
    recorded = make_track(truth.leader_speed, truth.leader_accel, truth.speed, truth.accel, truth.gap + drift)
    rolls = cal.rollout_windows(vc, [recorded], DT, 60.0)
    starts = np.cumsum([0] + [r.track.rows for r in rolls[:-1]])
    for r, a in zip(rolls, starts):
        assert r.speed[0] == recorded.speed[a] and r.gap[0] == recorded.gap[a]
    errs = np.concatenate([r.gap - r.track.gap for r in rolls])
    windowed = cal.score(vc, [recorded], DT, 60.0)
    assert windowed.gap_rmse == pytest.approx(np.sqrt(np.mean(errs ** 2)), rel=1e-12)
    whole = cal.score(vc, [recorded], DT)
    assert whole.gap_rmse == pytest.approx(np.sqrt(np.mean(drift ** 2)), rel=1e-6)  # the law itself is exact
    # window 0 starts where the truth does, so its error is the drift itself; window 1 starts
    # from the drifted spacing (3 m off the law's own state) and the law pulls back from it
    np.testing.assert_allclose(rolls[0].gap - rolls[0].track.gap, -drift[:600], atol=1e-8)
    assert abs(rolls[1].gap[0] - truth.gap[600]) == pytest.approx(drift[600])


def test_crash_counting_on_a_braking_leader():
    n = 1200  # 120 s: window 0 (0-60 s) the leader brakes 20 -> 2 m/s at 3 m/s², window 1 cruises
    t = np.arange(n) * DT
    vl = np.where(t < 10, 20.0, np.maximum(2.0, 20.0 - 3.0 * (t - 10)))
    vl[600:] = 2.0
    al = np.append(np.diff(vl) / DT, 0.0)
    track = make_track(vl, al, np.full(n, 20.0), np.zeros(n), np.full(n, 30.0))
    sleepy = klass(1e-3, 1e-3, 1.0, 2.0)  # barely reacts: keeps ~20 m/s
    track.speed[600:], track.gap[600:] = 2.0, sleepy.equilibrium_gap(2.0)  # window 1 starts at rest relative
    s = cal.score(sleepy, [track], DT, 60.0)
    assert s.rollouts == 2 and s.crashes == 1 and s.min_gap < 0
    first = cal.rollout_windows(sleepy, [track], DT, 60.0)[0].first_collision
    # at ~constant 20 m/s: 30 m = ∫(20 − vL) = 1.5·(t − 10)² while braking -> t ≈ 14.5 s
    assert first == pytest.approx(10 + np.sqrt(30 / 1.5), abs=0.3)
    alert = klass(0.5, 1.5, 0.6, 2.0)
    assert cal.score(alert, [track], DT, 60.0).crashes == 0


def test_calibrate_cli_on_recorded_excerpts(write_config, results_dir, capsys):
    import json
    from pathlib import Path

    from studies.calibration_variants import main

    data = Path(__file__).resolve().parent / "data" / "openacc"
    cfg = write_config(f"""
        seed = 1
        [recorded]
        format = "openacc"
        train = ["{data / 'mixed_dynamic_part7_excerpt.csv.gz'}"]
        test = ["{data / 'short_setting_dynamic_part26_excerpt.csv.gz'}"]
        vehicles = ["TESLA_MODELS", "TOYOTA_RAV4"]
        """)
    assert main([str(cfg), "--starts", "2"]) == 0
    report = json.loads((results_dir / "exp" / "calibration.json").read_text())
    assert sorted(report["cars"]) == ["TESLA_MODELS", "TOYOTA_RAV4"]
    models = report["cars"]["TESLA_MODELS"]
    assert list(models["test"]) == ["short_setting_dynamic_part26_excerpt"]  # RAV4 does not follow there
    assert report["cars"]["TOYOTA_RAV4"]["test"] == {}
    for kind in ("whole", "windows"):
        s = models["test"]["short_setting_dynamic_part26_excerpt"][kind]
        assert 0 < s["speed_rmse"] < 2.0 and s["crashes"] == 0
    assert "TESLA_MODELS" in capsys.readouterr().out
    not_recorded = write_config('seed = 1\n[profiles.c]\nkind = "cruise"\nspeed = 10.0\nduration = 5.0\n'
                                '[classes.a]\nK = [0.1, 0.5, 0.0]\ntau = 1.0\ndelta = 2.0\na_min = -3.0\na_max = 2.0\n'
                                '[vehicles.v]\nclass = "a"\ntrain = ["c"]\n', name="sumo")
    assert main([str(not_recorded)]) == 2


def test_leave_one_file_out_scores_each_held_out_training_file(write_config):
    from pathlib import Path

    from studies.calibration_variants import Variant, leave_one_file_out
    from sim.config.experiment import load_config
    from sim.recorded.importer import load_recorded

    data = Path(__file__).resolve().parent / "data" / "openacc"
    cfg = load_config(write_config(f"""
        seed = 1
        [recorded]
        format = "openacc"
        train = ["{data / 'mixed_dynamic_part7_excerpt.csv.gz'}", "{data / 'short_setting_dynamic_part26_excerpt.csv.gz'}"]
        vehicles = ["TESLA_MODELS", "TOYOTA_RAV4"]
        """))
    out = leave_one_file_out(load_recorded(cfg), 0.1, [Variant(lag=False)], starts=1)
    cars = out["nolag-segments-w0.1"]["cars"]
    assert list(cars) == ["TESLA_MODELS"]  # RAV4 has one training file: nothing to hold out
    assert sorted(cars["TESLA_MODELS"]["folds"]) == ["mixed_dynamic_part7_excerpt", "short_setting_dynamic_part26_excerpt"]
    assert all(f["speed_rmse"] > 0 for f in cars["TESLA_MODELS"]["folds"].values())
