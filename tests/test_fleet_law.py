"""The fleet prior of the Eq. 1-2 law: FedAvg of the parameters, personalization toward it, ω chosen on training files."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.recorded.calibration import calibrate, params_of, to_space
from sim.config.experiment import VehicleClass

from federated.data import VehicleData
from federated.model.kinds import fleet_law
from federated.model.folds import training_folds
from federated.model.kinds.physics_model import PhysicsDriverModel

from tests.conftest import wave
from tests.test_recorded_models import DT, drive

A = VehicleClass(name="CAR_A", K=(0.08, 0.4, 0.0), tau=1.2, delta=8.0, a_min=-6.0, a_max=4.0, actuator_lag=0.6)
B = VehicleClass(name="CAR_B", K=(0.2, 0.9, 0.0), tau=2.0, delta=4.0, a_min=-6.0, a_max=4.0, actuator_lag=0.3)


def test_fleet_prior_averages_log_parameters_with_the_fedavg_weights():
    ta, tb = params_of(A), params_of(B)
    got = fleet_law.fleet_prior({"a": ta, "b": tb}, {"a": 1.0, "b": 3.0})
    phi = 0.25 * to_space(ta) + 0.75 * to_space(tb)
    np.testing.assert_allclose(to_space(got), phi, rtol=0, atol=1e-12)
    # k_s and τ* (no shift) are weighted geometric means
    assert got[0] == pytest.approx(0.08 ** 0.25 * 0.2 ** 0.75)
    assert got[3] == pytest.approx(1.2 ** 0.25 * 2.0 ** 0.75)
    swapped = fleet_law.fleet_prior({"a": ta, "b": tb}, {"a": 3.0, "b": 1.0})
    assert abs(swapped[3] - 1.2) < abs(got[3] - 1.2)  # the heavier car pulls the prior its way
    np.testing.assert_allclose(fleet_law.fleet_prior({"a": ta}, {"a": 5.0}), ta, atol=1e-12)
    with pytest.raises(ValueError):
        fleet_law.fleet_prior({"a": ta, "b": tb}, {"a": 0.0, "b": 0.0})


def test_personalization_pulls_the_fit_toward_the_prior():
    trajs = [drive(A, wave(high=15, low=6), scenario="f0")]
    prior = params_of(B)
    free = [0, 1, 3, 4, 5]
    dist = []
    for omega in (0.0, 1e-3, 1e-1, 10.0):
        cal = calibrate(trajs, DT, lag=True, starts=2, seed=0, prior=prior, prior_weight=omega)
        dist.append(np.linalg.norm((to_space(params_of(cal.vehicle_class)) - to_space(prior))[free]))
    assert all(b <= a + 1e-9 for a, b in zip(dist, dist[1:]))  # monotone in ω
    assert dist[-1] < 0.2 * dist[0]
    own = calibrate(trajs, DT, lag=True, starts=2, seed=0)
    assert own.vehicle_class.tau == pytest.approx(A.tau, rel=0.05)  # ω = 0: the car's own law
    fed = fleet_law.personalize("CAR_A", trajs, DT, prior, float("inf"))
    np.testing.assert_allclose(params_of(fed.vehicle_class), prior)


def test_choose_omega_rule():
    def row(sp, gp, cr=0):
        return {"speed_rmse": sp, "gap_rmse": gp, "crashes": cr}
    table = {"a": {0.0: row(0.5, 2.0), 0.1: row(0.4, 2.1), float("inf"): row(0.3, 2.0, 1)},
             "b": {0.0: row(0.6, 3.0), 0.1: row(0.5, 3.1), float("inf"): row(0.2, 3.0)}}
    assert fleet_law.choose_omega(table) == 0.1  # inf adds a crash
    table["a"][0.1] = row(0.4, 2.5)
    table["b"][0.1] = row(0.5, 3.5)
    assert fleet_law.choose_omega(table) == 0.0  # 0.1's median gap is > 10 % worse


def _fleet():
    cars = {}
    for i, vc in enumerate((A, B)):
        name = f"CAR_{i}"
        train = {"f0": drive(dataclasses.replace(vc, name=name), wave(high=15, low=6 + i), vehicle=name, scenario="f0")}
        test = {"t0": drive(dataclasses.replace(vc, name=name), wave(high=12, low=4), vehicle=name, scenario="t0")}
        cars[name] = VehicleData(name, "recorded", train, test)
    return cars


def test_folds_alternate_the_training_files():
    trajs = {f"f{i}": drive(A, wave(high=15 - i, low=5 + i), scenario=f"f{i}") for i in range(5)}
    got = training_folds(VehicleData("CAR_A", "recorded", trajs, {}), parts=2)
    assert [n for n, _, _ in got] == ["f0+f2+f4", "f1+f3"]
    for _, train, held in got:
        assert {t.scenario for t in train} | {t.scenario for t in held} == set(trajs)
        assert not {t.scenario for t in train} & {t.scenario for t in held}
    one = training_folds(VehicleData("CAR_A", "recorded", {"f0": trajs["f0"]}, {}), parts=2)
    assert [n for n, _, _ in one] == ["first half", "second half"]


def test_omega_choice_never_reads_the_test_files():
    cars = _fleet()
    laws = {c: PhysicsDriverModel(calibrate(list(vd.train.values()), DT, lag=True, starts=1).vehicle_class, DT)
            for c, vd in cars.items()}
    grid = (0.0, 1e-2, float("inf"))
    table = fleet_law.omega_table(cars, laws, DT, grid)
    assert set(table) == set(cars) and all(set(t) == set(grid) for t in table.values())
    assert table["CAR_0"][0.0]["speed_rmse"] < 0.1  # own law, clean data: small fold error
    altered = {}
    for c, vd in cars.items():
        t = vd.test["t0"]
        bad = dataclasses.replace(t, speed=t.speed[::-1].copy() + 5.0, gap=t.gap * 0.1)
        altered[c] = dataclasses.replace(vd, test={"t0": bad, "t1": bad})
    again = fleet_law.omega_table(altered, laws, DT, grid)
    assert again == table
    assert fleet_law.choose_omega(again) == fleet_law.choose_omega(table)


def test_fleet_law_key_is_checked(tmp_path):
    from sim.config.experiment import ConfigError
    from federated.config import load_setup
    from tests.test_recorded_pipeline import CONFIG

    text = CONFIG.read_text().replace('"mixed_dynamic', f'"{CONFIG.parent}/mixed_dynamic').replace(
        '"short_setting', f'"{CONFIG.parent}/short_setting')
    path = tmp_path / "rec.toml"
    path.write_text(text)
    assert load_setup(path).prior.fleet_law is False
    path.write_text(text.replace('residual_scale = "per_car"', 'residual_scale = "per_car"\nfleet_law = true'))
    assert load_setup(path).prior.fleet_law is True
    path.write_text(text.replace('residual_scale = "per_car"', 'residual_scale = "per_car"\nfleet_law = 1'))
    with pytest.raises(ConfigError, match=r"rec\.toml: model\.fleet_law: must be true or false"):
        load_setup(path)
