"""``[model] residual_variance``: the physics-mean GP's "scaled" (c_r²·var r + σ_u², the default,
unchanged) vs "epistemic" (var r + σ_u²) predictive variance, its setting, and the fold
comparison that chooses between them without reading a test file (recorded uncertainty)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from sim.config.experiment import ConfigError

from federated.config import load_setup
from federated.data import VehicleData
from studies import variance_folds
from federated.model.features import training_pairs
from federated.model.kinds.gp_driver import GPDriverModel
from tests.test_recorded_uncertainty import DT, dense, physics_gp, trajectory

SMOKE = Path(__file__).parent / "data" / "openacc" / "recorded_smoke.toml"


def _far(model: GPDriverModel, x: np.ndarray) -> np.ndarray:
    """Raw inputs shifted far outside the conditioning set (every input + 50 of its scales)."""
    return x + 50.0 * np.asarray(model.features.scales)


def _sigma_u2(model: GPDriverModel, se2: float) -> float:
    """σ_u² recomputed from the dense posterior: max(σ_ε² + jitter, mean (r_j − c_r·r̄(z_j))²)."""
    r_bar = dense(model, model.cond_z)[0]
    return max(se2, float(np.mean((model.cond_t - model.residual_scale * r_bar) ** 2)))


@pytest.mark.parametrize("scale", [0.0, 0.4, 1.0])
def test_scaled_default_is_the_old_formula(scale):
    train = [trajectory(1), trajectory(2)]
    gp = physics_gp(scale, train)
    assert gp.residual_variance == "scaled" and "residual_variance" not in gp.to_payload()
    x, _ = training_pairs(gp.features, trajectory(3), DT)
    x = np.concatenate([x, _far(gp, x[:20])])
    mean, var = gp.predict_dist(x)
    z = gp.features.standardize_x(x)
    ts2 = gp.features.target_scale ** 2
    if scale == 0.0:  # the law alone and a constant variance, as before the option
        np.testing.assert_array_equal(mean, gp.features.unstandardize_y(gp.law_mean(z)))
        np.testing.assert_array_equal(var, gp.unexplained_var() * ts2)
    else:
        r_mean, r_var = gp._predictor.mean_and_variance(z, noise=False)
        np.testing.assert_array_equal(mean, gp.features.unstandardize_y(gp.law_mean(z) + scale * r_mean))
        np.testing.assert_array_equal(var, (scale * scale * r_var + gp.unexplained_var()) * ts2)


@pytest.mark.parametrize("scale", [0.0, 0.4, 1.0])
def test_epistemic_is_the_full_latent_variance_plus_sigma_u(scale):
    train = [trajectory(1), trajectory(2)]
    gp = physics_gp(scale, train)
    epi = gp.with_residual_variance("epistemic")
    x, _ = training_pairs(gp.features, trajectory(3), DT)
    x = np.concatenate([x, _far(gp, x[:20])])
    z = gp.features.standardize_x(x)
    ts2 = gp.features.target_scale ** 2
    m_s, v_s = gp.predict_dist(x)
    m_e, v_e = epi.predict_dist(x)
    np.testing.assert_array_equal(m_e, m_s)  # the mean is untouched (c_r = 0: the law alone)
    assert np.all(v_e >= v_s - 1e-15)
    _, var_r, se2 = dense(gp, z)
    su2 = _sigma_u2(gp, se2)
    assert epi.unexplained_var() == pytest.approx(su2, rel=1e-9)
    np.testing.assert_allclose(v_e, (np.maximum(var_r, 0.0) + su2) * ts2, rtol=1e-7, atol=1e-12 * ts2)
    so2 = float(np.exp(2 * gp.get_shared()["log_sigma_o"][0]))
    np.testing.assert_allclose(v_e[-20:], (so2 + su2) * ts2, rtol=1e-9)  # far from the data: σ_o² + σ_u²
    if scale < 1.0:  # and there strictly wider than the scaled variance
        assert np.all(v_e[-20:] > v_s[-20:] + 0.5 * so2 * ts2)


def test_epistemic_latent_part_does_not_depend_on_the_scale():
    train = [trajectory(1), trajectory(2)]
    x, _ = training_pairs(physics_gp(1.0, train).features, trajectory(3), DT)
    got = [physics_gp(c, train).with_residual_variance("epistemic").predict_dist(x, noise=False)[1]
           for c in (0.0, 0.3, 1.0)]
    assert np.all(got[0] > 0.0)
    for g in got[1:]:
        np.testing.assert_array_equal(g, got[0])
    # while the scaled one does (the check above could fail)
    assert not np.array_equal(physics_gp(0.3, train).predict_dist(x, noise=False)[1], got[0])


def test_mode_survives_copies_and_files_and_is_validated():
    gp = physics_gp(0.0, [trajectory(1)]).with_residual_variance("epistemic")
    assert gp.with_law(gp.law, 0.5).residual_variance == "epistemic"
    back = GPDriverModel.from_payload(gp.to_payload())
    assert back.residual_variance == "epistemic"
    x, _ = training_pairs(gp.features, trajectory(3), DT)
    np.testing.assert_array_equal(back.predict_dist(x)[1], gp.predict_dist(x)[1])
    with pytest.raises(ValueError, match="residual_variance"):
        gp.with_residual_variance("both")


def _config(tmp_path: Path, line: str) -> Path:
    text = SMOKE.read_text().replace("[model]\n", f"[model]\n{line}\n", 1)
    assert line in text
    path = tmp_path / "c.toml"
    for key in ("train", "test"):  # the data files next to the smoke config
        text = text.replace(f'{key} = ["', f'{key} = ["{SMOKE.parent}/', 1)
    path.write_text(text)
    return path


def test_setting_is_parsed_hashed_and_recorded(tmp_path):
    base = load_setup(_config(tmp_path, "# no residual_variance"))
    assert base.prior.residual_variance == "scaled"
    assert "residual_variance" not in base.prior.record()  # the default hashes and writes as before
    same = load_setup(_config(tmp_path, 'residual_variance = "scaled"'))
    epi = load_setup(_config(tmp_path, 'residual_variance = "epistemic"'))
    assert same.model_hash == base.model_hash
    assert epi.prior.residual_variance == "epistemic" and epi.prior.record()["residual_variance"] == "epistemic"
    assert epi.model_hash != base.model_hash
    for bad in ('"both"', "1", "true", '["epistemic"]'):
        path = _config(tmp_path, f"residual_variance = {bad}")
        with pytest.raises(ConfigError, match=rf"{path}: model.residual_variance"):
            load_setup(path)


def _car(n_files: int) -> VehicleData:
    train = {f"f{i}~s0": trajectory(20 + i, rows=500, scenario=f"f{i}") for i in range(n_files)}
    return VehicleData("car", "recorded", train, {"t~s0": trajectory(40, rows=500, scenario="t")})


@pytest.mark.parametrize("files", [1, 3])
def test_fold_comparison_never_reads_the_test_files(files):
    car = _car(files)
    models = {"personalized": {"car": physics_gp(0.0, list(car.train.values()))},
              "local": {"car": physics_gp(0.5, list(car.train.values()))}}
    table = variance_folds.variance_table(models, {"car": car})
    assert set(table["local"]["car"]) == {"scaled", "epistemic"}
    assert table["personalized"]["car"]["scaled"]["points"] == (499 * files if files > 1 else 498)
    t = car.test["t~s0"]
    bad = dataclasses.replace(t, speed=t.speed[::-1].copy() + 5.0, gap=t.gap * 0.1, accel=-t.accel)
    assert variance_folds.variance_table(models, {"car": dataclasses.replace(car, test={"t~s0": bad})}) == table
    moved = dataclasses.replace(car, train={k: dataclasses.replace(v, accel=v.accel + 0.5) for k, v in car.train.items()})
    assert variance_folds.variance_table(models, {"car": moved}) != table  # it does read the training files
    for method in table:  # c_r < 1: the epistemic fold intervals are at least as wide
        row = table[method]["car"]
        assert row["epistemic"]["width_95"] >= row["scaled"]["width_95"]
    assert variance_folds.decide(table) in ("scaled", "epistemic")


def _row(s: float, e: float) -> dict:
    return {"scaled": {"nlpd": s}, "epistemic": {"nlpd": e}}


def test_decision_rule():
    better = {"personalized": {"a": _row(1.0, 0.9), "b": _row(2.0, 1.8), "c": _row(0.0, 0.1)},
              "local": {"a": _row(1.0, 1.0), "b": _row(2.0, 1.9)}}
    assert variance_folds.decide(better) == "epistemic"
    tie = {"personalized": {"a": _row(1.0, 1.0)}, "local": {"a": _row(1.0, 0.5)}}
    assert variance_folds.decide(tie) == "scaled"  # personalized must be strictly lower
    local_worse = {"personalized": {"a": _row(1.0, 0.5)}, "local": {"a": _row(1.0, 1.01)}}
    assert variance_folds.decide(local_worse) == "scaled"


@pytest.mark.parametrize("variance", [None, "epistemic"])
def test_report_names_the_variance_it_scored(tmp_path, variance):
    import json

    from federated.report import uncertainty_sections as sections
    from federated.report.results import ExperimentResults
    from tests.test_fed_uncertainty import _entry, _metrics_with

    metrics = _metrics_with({"local": {"a": {"f": _entry(0.3, 0.95)}}, "personalized": {"a": {"f": _entry(0.2, 0.9)}}})
    metrics["recorded"] = {}
    for per_car in metrics["uncertainty"].values():
        per_car["a"]["f"]["rollout"]["window"] = 60.0
    metrics["settings"]["prior"] = {"residual_scale": "per_car", **({"residual_variance": variance} if variance else {})}
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    text = sections.section_uncertainty(ExperimentResults(tmp_path))
    assert ("with variance var r (the residual GP's full latent variance" in text) == (variance == "epistemic")
    assert ("with variance c_r²·var r + max" in text) == (variance is None)
