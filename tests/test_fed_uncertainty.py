"""Predictive variance of the GP models and the uncertainty scores (issue 10), on constructed cases."""
from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
import pytest

from sim.datasets.trace import Trace

from federated.data import VehicleData
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.features import make_feature_spec
from federated.model.gp.gaussian_process import JITTER, GPPredictor, GPSpec
from federated.model.kinds.residual_gaussian import ResidualGaussian
from federated.model.evaluation.sampled_rollout import sampled_rollouts
from federated.model.evaluation.uncertainty import coverage, gaussian_scores, interval_width, nlpd, score_predictor, z_value
from tests.numerics import assert_close


def _params(d: int, sigma_o: float, lengthscale, sigma_eps: float, weights=None) -> dict:
    p = {"log_sigma_o": np.array([math.log(sigma_o)]), "log_lengthscale": np.log(np.asarray(lengthscale, dtype=float)),
         "log_sigma_eps": np.array([math.log(sigma_eps)])}
    if weights is not None:
        p["mean_weights"] = np.asarray(weights, dtype=float)
    return p


def _dense(params, Z, t, Zs):
    """Independent posterior: dense K, numpy.linalg.solve, kernel written out point by point."""
    so2 = math.exp(2 * params["log_sigma_o"][0])
    ell = np.exp(params["log_lengthscale"])
    noise = math.exp(2 * params["log_sigma_eps"][0]) + JITTER

    def c(a, b):
        return np.array([[so2 * math.exp(-0.5 * float(np.sum(((x - y) / ell) ** 2))) for y in b] for x in a])

    w = params.get("mean_weights")
    m = (lambda X: w[0] + X @ w[1:]) if w is not None else (lambda X: np.zeros(len(X)))
    K = c(Z, Z) + noise * np.eye(len(Z))
    Ks = c(Zs, Z)
    mean = m(Zs) + Ks @ np.linalg.solve(K, t - m(Z))
    latent = so2 - np.einsum("ij,ji->i", Ks, np.linalg.solve(K, Ks.T))
    return mean, latent, latent + noise


@pytest.mark.parametrize("weights", [None, [0.3, -1.0, 0.5]])
def test_variance_matches_a_dense_solve_on_the_same_set(weights):
    rng = np.random.default_rng(0)
    Z = rng.uniform(-2, 2, (60, 2))
    t = np.sin(Z[:, 0]) + 0.1 * rng.standard_normal(60)
    Zs = rng.uniform(-3, 3, (25, 2))
    params = _params(2, 1.3, [0.7, 1.5], 0.2, weights)
    gp = GPPredictor(params, Z, t)
    mean, var_y = gp.mean_and_variance(Zs)
    ref_mean, ref_latent, ref_y = _dense(params, Z, t, Zs)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(mean, gp(Zs), rtol=1e-12, atol=1e-12)  # same mean as the replay's path
    np.testing.assert_allclose(var_y, ref_y, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(gp.variance(Zs, noise=False), ref_latent, rtol=1e-8, atol=1e-12)


def test_variance_limits_far_from_data_and_at_a_conditioning_point():
    sigma_o, sigma_eps = 1.7, 1e-2
    Z = np.array([[0.0], [5.0], [10.0]])  # isolated points (l = 0.5)
    gp = GPPredictor(_params(1, sigma_o, [0.5], sigma_eps), Z, np.array([0.1, -0.2, 0.3]))
    far = gp.variance(np.array([[100.0]]))[0]
    assert far == pytest.approx(sigma_o**2 + sigma_eps**2 + JITTER, rel=1e-12)
    assert gp.variance(np.array([[100.0]]), noise=False)[0] == pytest.approx(sigma_o**2, rel=1e-12)
    at = gp.variance(Z[1:2], noise=False)[0]
    eps2 = sigma_eps**2 + JITTER
    assert at == pytest.approx(sigma_o**2 * eps2 / (sigma_o**2 + eps2), rel=1e-6)  # one isolated point
    assert at == pytest.approx(sigma_eps**2, rel=0.02)
    # many repeated conditioning points: the latent variance shrinks, y's tends to σ_ε²
    Zr = np.zeros((50, 1))
    gr = GPPredictor(_params(1, sigma_o, [0.5], sigma_eps), Zr, np.zeros(50))
    assert gr.variance(Zr[:1])[0] == pytest.approx(eps2 * (1 + 1 / 50), rel=0.01)


def test_predict_dist_is_in_raw_units():
    features = make_feature_spec("dynamic")
    model = GPDriverModel(GPSpec(input_dim=4, mean="linear"), features,
                          _params(4, 0.8, [1, 2, 1, 3], 0.1, [0.1, 0.2, -0.3, 0.0, 0.5]))
    rng = np.random.default_rng(1)
    z = rng.standard_normal((40, 4))
    model.condition(z, rng.standard_normal(40))
    x = np.array([[25.0, 1.0, 12.0, 0.3], [40.0, -2.0, 20.0, -1.0]])
    mean, var = model.predict_dist(x)
    zs = features.standardize_x(x)
    np.testing.assert_allclose(mean, model.predict(x))
    np.testing.assert_allclose(var, model.predictor().variance(zs) * features.target_scale**2)


def test_a_calibrated_gaussian_gets_nominal_coverage_and_the_known_nlpd():
    rng = np.random.default_rng(2)
    n, sd = 200_000, 0.3
    mean = rng.uniform(-1, 1, n)
    y = mean + sd * rng.standard_normal(n)
    var = np.full(n, sd**2)
    for level in (0.5, 0.9, 0.95):
        assert coverage(mean, var, y, level) == pytest.approx(level, abs=0.004)
    # E[NLPD] = ½ log(2π σ²) + ½ for the true distribution
    assert nlpd(mean, var, y) == pytest.approx(0.5 * math.log(2 * math.pi * sd**2) + 0.5, abs=0.01)
    assert interval_width(var, 0.95) == pytest.approx(2 * 1.959964 * sd, rel=1e-6)
    # over-confident (σ halved): coverage falls below nominal, NLPD worse; under-confident: above
    tight, wide = gaussian_scores(mean, var / 4, y), gaussian_scores(mean, var * 4, y)
    calibrated = gaussian_scores(mean, var, y)
    assert tight["coverage_95"] < 0.75 and wide["coverage_95"] > 0.999
    assert tight["nlpd"] > calibrated["nlpd"] and wide["nlpd"] > calibrated["nlpd"]
    assert z_value(0.95) == pytest.approx(NormalDist().inv_cdf(0.975))


def _trajectory(steps=120, dt=0.1, noise=0.0, seed=0, k_v=1.0, rho=None):
    """A follower of gain k_v on Δv (a = k_v·Δv + noise) behind a braking leader, exact Euler steps.

    ``rho``: the noise is a stationary AR(1) of that lag-1 correlation (std ``noise``) instead of white.
    """
    rng = np.random.default_rng(seed)
    if rho is not None:
        from federated.model.evaluation.sampled_rollout import ar1_noise

        e = noise * ar1_noise(rng, steps, 1, rho)[:, 0]
        rng = iter(e)
        draw = lambda: next(rng)  # noqa: E731
    else:
        draw = None
    vl = np.interp(np.arange(steps) * dt, [0, 3, 6, 12], [15, 15, 10, 10])
    al = np.append(np.diff(vl) / dt, 0.0)
    v, gap = np.empty(steps), np.empty(steps)
    v[0], gap[0] = 15.0, 25.0
    for k in range(steps - 1):
        a = k_v * (vl[k] - v[k]) + (draw() if draw else noise * rng.standard_normal())
        v[k + 1] = v[k] + a * dt
        gap[k + 1] = gap[k] + dt * ((vl[k] + vl[k + 1]) - (v[k] + v[k + 1])) / 2
    accel = np.append(np.diff(v) / dt, 0.0)
    return Trace("v", "s", dt, np.arange(steps) * dt, vl, al, v, accel, gap)


def _law(features, k_v=1.0):
    i = features.inputs.index("dv")
    return lambda x: k_v * np.atleast_2d(x)[:, i]


def test_residual_gaussian_is_a_pluggable_calibrated_baseline():
    features = make_feature_spec("dynamic")
    from federated.model.features import training_pairs

    train = _trajectory(steps=3000, noise=0.4, seed=3)
    x, y = training_pairs(features, train, train.step_length)
    baseline = ResidualGaussian(features, _law(features), x, y)
    assert baseline.residual_var == pytest.approx(0.16, rel=0.06)
    record, band = score_predictor(baseline, _trajectory(steps=3000, noise=0.4, seed=4), seed=0, samples=24)
    one = record["one_step"]
    assert one["coverage_95"] == pytest.approx(0.95, abs=0.015) and one["coverage_90"] == pytest.approx(0.90, abs=0.02)
    assert one["nlpd"] == pytest.approx(0.5 * math.log(2 * math.pi * 0.16) + 0.5, abs=0.05)
    assert record["rollout"]["samples"] == 24 and 0.0 <= record["rollout"]["inside_5_95"] <= 1.0
    assert len(band) == 3 and all(b.shape == (3000,) for b in band)
    # an over-confident version of the same law (variance / 9) covers far less
    tight = ResidualGaussian(features, _law(features), x, y)
    tight.residual_var /= 9
    assert score_predictor(tight, _trajectory(steps=3000, noise=0.4, seed=4), 0, 24)[0]["one_step"]["coverage_95"] < 0.6


def test_sampled_rollouts_are_seeded_batched_and_bracket_a_noisy_trace():
    features = make_feature_spec("dynamic")
    from federated.model.features import training_pairs

    train = _trajectory(steps=2000, noise=0.3, seed=5)
    baseline = ResidualGaussian(features, _law(features), *training_pairs(features, train, 0.1))
    test = _trajectory(noise=0.3, seed=6)
    args = (baseline, test.leader_speed, test.leader_accel, 0.1, float(test.speed[0]), float(test.gap[0]))
    a = sampled_rollouts(*args, samples=20, seed=11)
    b = sampled_rollouts(*args, samples=20, seed=11)
    c = sampled_rollouts(*args, samples=20, seed=12)
    assert a.speeds.shape == (20, test.speed.size)
    np.testing.assert_array_equal(a.speeds, b.speeds)  # deterministic for a seed
    assert not np.array_equal(a.speeds, c.speeds)
    assert np.all(a.low <= a.median) and np.all(a.median <= a.high)
    assert a.inside(test.speed) >= 0.8  # the true law with the true noise brackets its own trace
    # a zero-variance predictor collapses the band onto the deterministic rollout
    baseline.residual_var = 1e-12
    z = sampled_rollouts(*args, samples=20, seed=11)
    assert z.mean_width() < 1e-4


def _metrics_with(unc: dict) -> dict:
    return {"experiment": "exp2_x", "uncertainty": unc,
            "settings": {"features": {"target": "next_accel"},
                         "vehicles": {"a": {"train": ["osc"]}, "b": {"train": ["osc"]}}}}


def _entry(nlpd_value: float, cov95: float, inside: float = 0.9) -> dict:
    return {"one_step": {"points": 100, "nlpd": nlpd_value, "coverage_90": cov95 - 0.04, "coverage_95": cov95,
                         "width_90": 1.0, "width_95": 1.2, "reliability": {"0.5": 0.5, "0.95": cov95}},
            "rollout": {"samples": 32, "inside_5_95": inside, "width_5_95": 0.1}}


def test_report_sections_read_verdicts_and_comparisons_from_the_numbers(tmp_path):
    import json

    from federated.report import uncertainty_sections as sections
    from federated.report.results import ExperimentResults

    assert [sections.verdict(c) for c in (0.5, 0.95, 0.999)] == ["over-confident", "calibrated", "under-confident"]
    unc = {"local": {"a": {"hold": _entry(0.30, 0.95)}, "b": {"hold": _entry(0.10, 0.95)}},
           "personalized": {"a": {"hold": _entry(0.20, 0.93, 0.85)}, "b": {"hold": _entry(0.50, 0.70, 0.5)}}}
    (tmp_path / "metrics.json").write_text(json.dumps(_metrics_with(unc)))
    results = ExperimentResults(tmp_path)
    table = sections.section_uncertainty(results)
    assert "| personalized | b | 0.500 | 0.660 | 0.700 |" in table and "over-confident" in table
    sharing = sections.section_uncertainty_sharing(results)
    assert "better in 1, worse in 1 and about equal in 0" in sharing
    assert "`hold` worse (NLPD 0.500 vs 0.100, Δ +0.400" in sharing
    targets = sections.section_uncertainty_targets(results)
    # coverage 0.70 for b fails the band; median ΔNLPD = (−0.1 + 0.4)/2 = +0.15; min inside 0.5 (held out)
    assert "| hold | personalized | 0.700-0.930 | no | +0.150 | no | 0.500 | no |" in targets


def test_score_models_rolls_out_on_held_out_scenarios_and_is_deterministic():
    from types import SimpleNamespace

    from federated.model.features import training_pairs
    from federated.model.evaluation.uncertainty import score_models

    features = make_feature_spec("dynamic")
    train = _trajectory(steps=600, noise=0.3, seed=7)
    baseline = ResidualGaussian(features, _law(features), *training_pairs(features, train, 0.1))
    vehicle = VehicleData("v", "", train={"seen": train}, test={"seen": train, "new": _trajectory(noise=0.3, seed=8)})
    data = SimpleNamespace(vehicles={"v": vehicle})
    models = {"calibrated": {"v": baseline}}
    first, bands = score_models(models, data, seed=5)
    again, _ = score_models(models, data, seed=5)
    other, _ = score_models(models, data, seed=6)
    assert first == again and first != other
    from federated.model.evaluation.uncertainty import residual_autocorrelation

    rho = first["calibrated"]["v"]["new"]["rollout"]["rho"]  # ρ of the vehicle's own training trajectories
    assert rho == residual_autocorrelation(baseline, [train]) and 0.0 <= rho <= 0.999
    assert "rollout" in first["calibrated"]["v"]["new"] and "rollout" not in first["calibrated"]["v"]["seen"]
    assert bands["calibrated"]["v"]["seen"] is None and first["calibrated"]["v"]["new"]["rollout"]["samples"] == 20
    everywhere, _ = score_models(models, data, seed=5, rollouts="all")
    assert "rollout" in everywhere["calibrated"]["v"]["seen"]
    assert everywhere["calibrated"]["v"]["new"] == first["calibrated"]["v"]["new"]  # seeds independent of order


def test_a_fleet_gets_rollout_bands_for_at_most_the_cap_evenly_spread():
    from federated.model.evaluation.uncertainty import ROLLOUT_VEHICLES, rollout_vehicles

    few = [f"v{i}" for i in range(5)]
    assert rollout_vehicles(few) == set(few)
    fleet = [f"car-{i:03d}" for i in range(240)]
    chosen = rollout_vehicles(reversed(fleet))  # order given does not matter
    assert len(chosen) == ROLLOUT_VEHICLES and {"car-000", "car-239"} <= chosen
    picked = sorted(int(v[4:]) for v in chosen)
    assert max(b - a for a, b in zip(picked, picked[1:])) <= 11  # spread over the fleet, not its head


def test_ar1_draws_have_the_stated_lag1_correlation_and_unit_variance():
    from federated.model.evaluation.sampled_rollout import ar1_noise

    for rho in (0.0, 0.5, 0.9, 0.98):
        e = ar1_noise(np.random.default_rng(3), 2000, 400, rho)  # 400 independent chains of 2000 steps
        assert e.shape == (2000, 400)
        assert np.var(e) == pytest.approx(1.0, abs=0.03 if rho < 0.95 else 0.08)
        assert np.var(e[0]) == pytest.approx(1.0, abs=0.2)  # stationary from the first step
        assert np.var(e[-1]) == pytest.approx(1.0, abs=0.2)
        lag1 = float(np.sum(e[:-1] * e[1:]) / np.sqrt(np.sum(e[:-1] ** 2) * np.sum(e[1:] ** 2)))
        assert lag1 == pytest.approx(rho, abs=0.01)
    np.testing.assert_array_equal(ar1_noise(np.random.default_rng(4), 50, 7, 0.8),
                                  ar1_noise(np.random.default_rng(4), 50, 7, 0.8))  # deterministic for a seed
    assert ar1_noise(np.random.default_rng(4), 0, 7, 0.8).shape == (0, 7)
    with pytest.raises(ValueError):
        ar1_noise(np.random.default_rng(4), 5, 2, 1.0)


def test_rho_zero_rollouts_are_bit_identical_to_independent_draws():
    from federated.model.features import inputs_from_state, training_pairs
    from federated.model.evaluation.sampled_rollout import ar1_noise, sampled_track_rollouts

    features = make_feature_spec("dynamic")
    np.testing.assert_array_equal(ar1_noise(np.random.default_rng(9), 30, 5, 0.0),
                                  np.random.default_rng(9).standard_normal((30, 5)))
    train = _trajectory(steps=600, noise=0.3, seed=5)
    model = ResidualGaussian(features, _law(features), *training_pairs(features, train, 0.1))
    t = _trajectory(noise=0.3, seed=6)
    args = (model, t.leader_speed, t.leader_accel, 0.1, float(t.speed[0]), float(t.gap[0]))
    band = sampled_rollouts(*args, samples=8, seed=2, rho=0.0)
    # the pre-AR(1) loop, written out: iid standard normals of shape (T−1, S)
    eps = np.random.default_rng(2).standard_normal((t.speed.size - 1, 8))
    v, g, a_prev = np.empty((t.speed.size, 8)), np.empty((t.speed.size, 8)), np.zeros(8)
    v[0], g[0] = t.speed[0], t.gap[0]
    for k in range(t.speed.size - 1):
        x = inputs_from_state(features, gap=g[k], speed=v[k], leader_speed=np.full(8, t.leader_speed[k]),
                              accel=a_prev, leader_accel=np.full(8, t.leader_accel[k]))
        mean, var = model.predict_dist(x)
        v[k + 1] = np.maximum(0.0, v[k] + (mean + np.sqrt(var) * eps[k]) * 0.1)
        a_prev = (v[k + 1] - v[k]) / 0.1
        g[k + 1] = g[k] + 0.1 * ((t.leader_speed[k] + t.leader_speed[k + 1]) - (v[k] + v[k + 1])) / 2.0
    assert_close(band.speeds, v.T)  # another code path: to rounding
    np.testing.assert_array_equal(band.speeds, sampled_rollouts(*args, samples=8, seed=2).speeds)  # the default
    batched = sampled_track_rollouts(model, [t], 0.1, samples=8, seed=2)[0]
    np.testing.assert_array_equal(batched.speeds, sampled_track_rollouts(model, [t], 0.1, 8, 2, rho=0.0)[0].speeds)
    # a correlated draw keeps the seed's determinism and widens the band of the same model
    wide = sampled_rollouts(*args, samples=40, seed=2, rho=0.95)
    np.testing.assert_array_equal(wide.speeds, sampled_rollouts(*args, samples=40, seed=2, rho=0.95).speeds)
    assert wide.mean_width() > 1.5 * sampled_rollouts(*args, samples=40, seed=2).mean_width()


@pytest.mark.parametrize("rho", [0.0, 0.6, 0.9])
def test_residual_autocorrelation_recovers_a_known_rho(rho):
    from federated.model.features import training_pairs
    from federated.model.evaluation.uncertainty import residual_autocorrelation

    features = make_feature_spec("dynamic")
    train = [_trajectory(steps=1500, noise=0.3, seed=20 + i, rho=rho) for i in range(3)]
    pairs = [training_pairs(features, t, 0.1) for t in train]
    model = ResidualGaussian(features, _law(features), np.concatenate([p[0] for p in pairs]),
                             np.concatenate([p[1] for p in pairs]))
    est = residual_autocorrelation(model, train, max_rows=4500)
    assert est == pytest.approx(rho, abs=0.05)
    assert 0.0 <= est <= 0.999
    assert residual_autocorrelation(model, [train[:2], [train[2]]], max_rows=4500) == est  # nested segment lists
    assert residual_autocorrelation(model, train, max_rows=600) == pytest.approx(rho, abs=0.12)  # capped rows
    assert residual_autocorrelation(model, []) == 0.0
