"""Familiar vs novel test rows (federated.model.evaluation.novelty): the line d* comes from the training files
alone, classifies far and near rows as it should, and splits the one-step scores exactly; the
report section reads them."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from federated.data import ExperimentData, VehicleData
from federated.model.features import training_pairs
from federated.model.evaluation.novelty import QUANTILE, fit_novelty
from federated.model.kinds.physics_model import PhysicsDriverModel
from federated.model.evaluation.uncertainty import gaussian_scores, novelty_record, one_step, score_recorded
from federated.records import rounded
from federated.report.novelty_sections import section_novelty
from federated.report.results import ExperimentResults
from tests.test_recorded_uncertainty import DT, LAW, trajectory


def _car(test: dict | None = None) -> VehicleData:
    train = {f"t{i}~s0": trajectory(i, rows=300, scenario=f"t{i}") for i in (1, 2, 3)}
    return VehicleData("car", "", train, test or {"f~s0": trajectory(9, rows=300, scenario="f")})


def _shifted(seed: int, gap: float) -> object:
    t = trajectory(seed, rows=300, scenario="far")
    return dataclasses.replace(t, gap=t.gap + gap)


def test_the_line_is_the_fold_quantile_and_never_reads_the_test_data():
    features = PhysicsDriverModel(LAW, DT).features
    car = _car()
    line = fit_novelty(features, car)
    # d* recomputed by brute force: each held-out file's rows to the other files' rows
    z = {k: features.standardize_x(training_pairs(features, t, DT)[0]) for k, t in car.train.items()}
    d = [np.min(np.linalg.norm(z[k][:, None, :] - np.concatenate([z[o] for o in z if o != k])[None], axis=-1), axis=1)
         for k in z]
    assert line.threshold == pytest.approx(np.quantile(np.concatenate(d), QUANTILE), rel=1e-12)
    other = fit_novelty(features, _car({"f~s0": _shifted(5, 80.0)}))
    assert other.threshold == line.threshold and np.array_equal(other.reference, line.reference)


def test_training_rows_are_familiar_and_far_rows_novel():
    features = PhysicsDriverModel(LAW, DT).features
    car = _car()
    line = fit_novelty(features, car)
    x_train = training_pairs(features, car.train["t1~s0"], DT)[0]
    assert not line.novel(x_train).any()  # distance 0 to themselves
    x_far = training_pairs(features, _shifted(5, 80.0), DT)[0]  # 80 m more gap: no training row near
    assert line.novel(x_far).all()
    assert line.novel(np.empty((0, features.dim))).shape == (0,)


def test_novelty_record_splits_the_scores_exactly():
    rng = np.random.default_rng(0)
    mean, var, y = rng.normal(0, 1, 200), rng.uniform(0.5, 2, 200), rng.normal(0, 1, 200)
    novel = np.zeros(200, dtype=bool)
    novel[150:] = True
    rec = novelty_record(mean, var, y, novel, 1.5)
    assert rec["threshold"] == 1.5 and rec["novel_fraction"] == 0.25
    assert rec["familiar"]["points"] == 150 and rec["novel"]["points"] == 50
    assert rec["novel"]["coverage_95"] == gaussian_scores(mean[150:], var[150:], y[150:])["coverage_95"]
    assert rec["familiar"]["nlpd"] == gaussian_scores(mean[:150], var[:150], y[:150])["nlpd"]
    none = novelty_record(mean, var, y, np.zeros(200, dtype=bool), 1.0)
    assert none["novel"] == {"points": 0} and none["familiar"]["points"] == 200


def test_score_recorded_and_the_report_section_show_the_far_file(tmp_path):
    car = _car({"near~s0": trajectory(9, rows=300, scenario="near"), "far~s0": _shifted(5, 80.0)})
    data = ExperimentData("x", DT, {}, {"car": car})
    model = PhysicsDriverModel(LAW, DT, residual_std=0.2)
    scores, _ = score_recorded({"calibrated": {"car": model}}, data, seed=1, samples=4)
    far, near = scores["calibrated"]["car"]["far"]["novelty"], scores["calibrated"]["car"]["near"]["novelty"]
    assert far["novel_fraction"] == 1.0 and near["novel_fraction"] < 0.2
    mean, var, y = one_step(model, car.test["near~s0"])
    assert near["familiar"]["points"] + near["novel"]["points"] == y.size
    (tmp_path / "metrics.json").write_text(json.dumps({"uncertainty": rounded(scores)}))
    text = section_novelty(ExperimentResults(tmp_path))
    assert "## Known territory" in text and "| calibrated |" in text
    assert "| car | far | 299 (100.0%)" in text
    (tmp_path / "metrics.json").write_text(json.dumps({"uncertainty": {}}))
    assert section_novelty(ExperimentResults(tmp_path)) is None


def test_a_method_reading_other_features_gets_no_split():
    from federated.model.kinds.gp_driver import GPDriverModel
    from federated.model.features import make_feature_spec
    from federated.model.gp.gaussian_process import GPSpec

    car = _car({"far~s0": _shifted(5, 80.0)})
    data = ExperimentData("x", DT, {}, {"car": car})
    law = PhysicsDriverModel(LAW, DT, residual_std=0.2)
    other = make_feature_spec("dynamic", ("gap", "dv", "speed"))
    gp = GPDriverModel(GPSpec(other.dim, "zero", cond_cap=32), other)
    x, y = training_pairs(other, car.train["t1~s0"], DT)
    gp.condition(other.standardize_x(x), other.standardize_y(y))
    scores, _ = score_recorded({"calibrated": {"car": law}, "local": {"car": gp}}, data, seed=1, samples=4)
    assert scores["calibrated"]["car"]["far"]["novelty"]["novel_fraction"] == 1.0
    assert "novelty" not in scores["local"]["car"]["far"] and "one_step" in scores["local"]["car"]["far"]
