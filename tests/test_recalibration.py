"""Recalibration of the one-step predictive on training-file folds (federated.model.selection.recalibration):
the rule recovers a known scale and tail, its scores match the Gaussian ones in the Gaussian
limit, and the fitted (s, ν) never depend on the test files."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from federated.data import ExperimentData, VehicleData
from federated.model.selection import recalibration
from federated.model.features import training_pairs
from federated.model.kinds.gp_mixture import GPMixture
from federated.model.kinds.physics_model import PhysicsDriverModel
from federated.model.evaluation.uncertainty import gaussian_scores
from tests.test_recorded_uncertainty import DT, LAW, physics_gp, trajectory


def test_rule_recovers_a_gaussian_scale_twice_the_models():
    rng = np.random.default_rng(0)
    sigma = rng.uniform(0.5, 1.5, 20000)  # the model's σ per point; the truth is 2σ
    y = 2.0 * sigma * rng.standard_normal(sigma.size)
    rec = recalibration.fit([y[:10000] / sigma[:10000], y[10000:] / sigma[10000:]])
    assert rec.scale == pytest.approx(2.0, rel=0.03)
    assert rec.nu >= 30 and rec.points == 20000 and rec.folds == 2
    fresh = 2.0 * sigma * rng.standard_normal(sigma.size)
    raw = gaussian_scores(np.zeros_like(sigma), sigma ** 2, fresh)
    new = recalibration.scores(np.zeros_like(sigma), sigma ** 2, fresh, rec)
    assert raw["coverage_95"] < 0.7  # over-confident by a factor 2
    assert new["coverage_95"] == pytest.approx(0.95, abs=0.01)
    assert new["reliability"]["0.5"] == pytest.approx(0.5, abs=0.02)
    assert new["nlpd"] < raw["nlpd"] - 0.5


def test_rule_recovers_heavy_tails():
    rng = np.random.default_rng(1)
    u = 0.5 * rng.standard_t(3.0, 30000)
    rec = recalibration.fit([u])
    assert 2.0 <= rec.nu <= 5.0 and rec.scale == pytest.approx(0.5, rel=0.1)
    fresh = 0.5 * rng.standard_t(3.0, 30000)
    zero, one = np.zeros_like(fresh), np.ones_like(fresh)
    new = recalibration.scores(zero, one, fresh, rec)
    for p in ("0.1", "0.5", "0.95", "0.99"):
        assert new["reliability"][p] == pytest.approx(float(p), abs=0.015)
    # a Gaussian variance factor can match one level only: at its own 95 % it is off at 50 % and 99 %
    s = float(np.quantile(np.abs(u), 0.95)) / 1.96
    gauss = gaussian_scores(zero, np.full_like(fresh, s * s), fresh)
    assert gauss["reliability"]["0.5"] > 0.56 and gauss["reliability"]["0.99"] < 0.98


def test_scores_reduce_to_gaussian_scores():
    rng = np.random.default_rng(2)
    mean, var = rng.normal(size=500), rng.uniform(0.1, 2.0, 500)
    y = mean + np.sqrt(var) * rng.standard_normal(500)
    g = recalibration.Recalibration(1.7, math.inf, 0, 0)
    assert recalibration.scores(mean, var, y, g) == gaussian_scores(mean, 1.7 ** 2 * var, y)
    big = recalibration.scores(mean, var, y, recalibration.Recalibration(1.7, 1e7, 0, 0))
    ref = gaussian_scores(mean, 1.7 ** 2 * var, y)
    assert big["nlpd"] == pytest.approx(ref["nlpd"], abs=1e-5)
    assert big["width_95"] == pytest.approx(ref["width_95"], rel=1e-5)
    assert recalibration.t_nll(y, 1.3, 1e8) == pytest.approx(recalibration.t_nll(y, 1.3, math.inf), abs=1e-6)


def _car(n_files: int = 3) -> VehicleData:
    train = {f"f{i}~s0": trajectory(20 + i, rows=500, scenario=f"f{i}") for i in range(n_files)}
    test = {"t~s0": trajectory(40, rows=500, scenario="t")}
    return VehicleData("car", "recorded", train, test)


def test_fold_residuals_hold_out_each_training_file():
    car = _car(3)
    model = PhysicsDriverModel(LAW, DT, residual_std=0.01)  # a tiny σ: over-confident raw
    res = recalibration.fold_residuals(model, car)
    assert [r.size for r in res] == [499, 499, 499]
    # each fold's σ is the law's residual std on the *other* files, not the model's 0.01
    assert 0.3 < float(np.std(np.concatenate(res))) < 3.0
    one = recalibration.fold_residuals(model, _car(1))
    assert [r.size for r in one] == [249, 249]  # one file: its halves


def test_recalibrated_gp_covers_a_new_file_when_the_raw_one_is_overconfident():
    car = _car(3)
    gp = physics_gp(1.0, list(car.train.values()))
    p = gp.get_shared()
    p["log_sigma_eps"] = np.array([np.log(0.005)])  # a noise level far below the data's (0.05 white + residual)
    gp.set_shared(p)
    x, y = training_pairs(gp.features, trajectory(41, rows=2000, scenario="new"), DT)
    mean, var = gp.predict_dist(x)
    rec = recalibration.fit(recalibration.fold_residuals(gp, car))
    raw = gaussian_scores(mean, var, y)
    new = recalibration.scores(mean, var, y, rec)
    assert rec.scale > 2.0
    assert raw["coverage_95"] < 0.6
    assert 0.92 <= new["coverage_95"] <= 0.97
    assert new["nlpd"] < raw["nlpd"]


def test_recalibration_never_reads_the_test_files():
    car = _car(2)
    models = {"calibrated": {"car": PhysicsDriverModel(LAW, DT, residual_std=0.2)},
              "local": {"car": physics_gp(0.5, list(car.train.values()))}}
    data = ExperimentData("x", DT, {}, {"car": car})
    fitted, record = recalibration.fit_models(models, data)
    t = car.test["t~s0"]
    bad = dataclasses.replace(t, speed=t.speed[::-1].copy() + 5.0, gap=t.gap * 0.1, accel=-t.accel)
    altered = ExperimentData("x", DT, {}, {"car": dataclasses.replace(car, test={"t~s0": bad})})
    fitted2, record2 = recalibration.fit_models(models, altered)
    assert fitted2 == fitted and record2 == record
    # the scores do read them (the check above could fail)
    assert recalibration.score_files(models, altered, fitted) != recalibration.score_files(models, data, fitted)
    # and the fit does read the training files
    moved = ExperimentData("x", DT, {}, {"car": dataclasses.replace(car, train={k: dataclasses.replace(
        v, accel=v.accel + 0.5) for k, v in car.train.items()})})
    assert recalibration.fit_models(models, moved)[0] != fitted


def test_an_apfl_mix_is_refitted_on_a_fold_gp_by_gp_its_alpha_kept():
    """APFL's model (a mix of a personal and a global GP) on a recorded car: each GP conditioned on the fold's
    files, as each alone would be; the fold residuals are those of the mix of the two fold models."""
    car = _car(3)
    files = list(car.train.values())
    personal, global_ = physics_gp(0.5, files), physics_gp(1.0, files)
    mix = GPMixture(personal, global_, 0.3)
    fold = recalibration.fold_model(mix, files[:2])
    assert isinstance(fold, GPMixture) and fold.alpha == 0.3
    x, _ = training_pairs(mix.features, files[2], DT)
    for got, alone in ((fold.personal, recalibration.fold_model(personal, files[:2])),
                       (fold.global_, recalibration.fold_model(global_, files[:2]))):
        np.testing.assert_allclose(got.predict_dist(x)[0], alone.predict_dist(x)[0], rtol=1e-12, atol=1e-12)
    assert not np.allclose(fold.predict(x), mix.predict(x), rtol=1e-6)  # the fold held file 3 out
    assert [r.size for r in recalibration.fold_residuals(mix, car)] == [499, 499, 499]
