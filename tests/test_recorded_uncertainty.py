"""Predictive distributions of the recorded-data models (issue 10 on real data): the calibrated
law's Gaussian residual model, the physics-mean GP's variance against a dense solve, the
batched sampled rollouts and the per-file scores."""
from __future__ import annotations

import numpy as np
import pytest

from sim.config.experiment import VehicleClass

from sim.datasets.trace import Trace

from federated.data import ExperimentData, VehicleData
from federated.model.features import make_feature_spec, training_pairs
from federated.model.gp.gaussian_process import JITTER, GPSpec, initial_params
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.kinds.physics_mean import LawMean
from federated.model.kinds.physics_model import LAW_INPUTS, PhysicsDriverModel, one_step_residual
from federated.model.evaluation.sampled_rollout import sampled_rollouts, sampled_track_rollouts
from federated.model.evaluation.uncertainty import coverage, nlpd, score_recorded

DT = 0.1
LAW = VehicleClass(name="car", K=(0.08, 0.3, 0.0), tau=1.4, delta=6.0, a_min=-4.0, a_max=2.5, actuator_lag=0.4)


def trajectory(seed: int, rows: int = 400, scenario: str = "file", segment: int = 0) -> Trace:
    """A follower driven by LAW plus a smooth state-dependent residual and white noise."""
    rng = np.random.default_rng(seed)
    vl = 15.0 + 3.0 * np.sin(np.arange(rows) * DT / 6.0 + seed)
    al = np.gradient(vl, DT)
    model = PhysicsDriverModel(LAW, DT)
    v, gap, a = np.empty(rows), np.empty(rows), np.zeros(rows)
    v[0], gap[0] = 15.0, 6.0 + 1.4 * 15.0
    for k in range(rows - 1):
        u = float(model.accel_command(gap=gap[k:k + 1], speed=v[k:k + 1], leader_speed=vl[k:k + 1],
                                      accel=a[k:k + 1], leader_accel=al[k:k + 1])[0])
        u += 0.3 * np.sin(0.4 * (vl[k] - v[k]) + 0.2 * v[k]) + 0.05 * rng.standard_normal()
        v[k + 1] = max(0.0, v[k] + u * DT)
        a[k + 1] = (v[k + 1] - v[k]) / DT
        gap[k + 1] = gap[k] + DT * ((vl[k] + vl[k + 1]) - (v[k] + v[k + 1])) / 2.0
    return Trace("car", scenario, DT, np.arange(rows) * DT, vl, al, v, a, gap, segment)


def physics_gp(scale: float, train: list[Trace]) -> GPDriverModel:
    features = make_feature_spec("dynamic", LAW_INPUTS)
    spec = GPSpec(features.dim, "zero", 128)
    params = initial_params(spec)
    params["log_sigma_eps"] = np.array([np.log(0.02)])
    model = GPDriverModel(spec, features, params, law_prior=LawMean(features, LAW, DT), residual_scale=scale)
    pairs = [training_pairs(features, t, DT) for t in train]
    x, y = np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])
    model.condition(features.standardize_x(x), features.standardize_y(y))
    return model


def dense(model: GPDriverModel, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Residual GP posterior (mean, latent variance) by a dense solve, and σ_ε² + jitter (standardised)."""
    p = model.get_shared()
    so2, ell, se2 = np.exp(2 * p["log_sigma_o"][0]), np.exp(p["log_lengthscale"]), np.exp(2 * p["log_sigma_eps"][0]) + JITTER

    def k(a, b):
        d = (a[:, None, :] - b[None, :, :]) / ell
        return so2 * np.exp(-0.5 * (d ** 2).sum(-1))

    Z, r = model.cond_z, model.cond_t
    K = k(Z, Z) + se2 * np.eye(len(Z))
    ks = k(z, Z)
    mean = ks @ np.linalg.solve(K, r)
    var = so2 - np.einsum("ij,ji->i", ks, np.linalg.solve(K, ks.T))
    return mean, var, se2


def test_calibrated_predict_dist_is_law_and_training_residual_variance():
    train = [trajectory(1), trajectory(2)]
    model = PhysicsDriverModel(LAW, DT, residual_std=0.0)
    model.residual_std = float(np.std(one_step_residual(model, train)))
    x, y = training_pairs(model.features, train[0], DT)
    mean, var = model.predict_dist(x)
    resid = one_step_residual(model, train[:1])  # the same law through the state arrays
    np.testing.assert_allclose(y - mean, resid, atol=1e-12)
    np.testing.assert_allclose(var, model.residual_std ** 2)
    assert model.residual_std > 0.05  # the residual signal and noise are in it
    np.testing.assert_array_equal(model.predict_dist(x, noise=False)[1], 0.0)
    # fitted on the training residual e: NLPD on the training steps = ½ log(2π s²) + mean(e²)/(2 s²)
    allx = np.concatenate([training_pairs(model.features, t, DT)[0] for t in train])
    ally = np.concatenate([training_pairs(model.features, t, DT)[1] for t in train])
    e, s2 = one_step_residual(model, train), model.residual_std ** 2
    assert nlpd(*model.predict_dist(allx), ally) == pytest.approx(0.5 * np.log(2 * np.pi * s2) + np.mean(e ** 2) / (2 * s2))
    assert np.mean(e ** 2) == pytest.approx(s2 + np.mean(e) ** 2)  # s is the std about the mean residual


@pytest.mark.parametrize("scale", [0.0, 0.4, 1.0])
def test_physics_mean_predict_dist_against_dense_solve(scale):
    model = physics_gp(scale, [trajectory(3)])
    f = model.features
    x, _ = training_pairs(f, trajectory(4), DT)
    z = f.standardize_x(x)
    r_mean, r_var, se2 = dense(model, z)
    rc_mean, _, _ = dense(model, model.cond_z)
    left = float(np.mean((model.cond_t - scale * rc_mean) ** 2))
    noise = max(se2, left)
    mean, var = model.predict_dist(x)
    np.testing.assert_allclose(mean, f.unstandardize_y(model.law_mean(z) + scale * r_mean), atol=1e-8)
    np.testing.assert_allclose(var, (scale ** 2 * r_var + noise) * f.target_scale ** 2, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(model.predict_dist(x, noise=False)[1], scale ** 2 * r_var * f.target_scale ** 2,
                               rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(mean, model.predict(x), atol=1e-10)  # the replay's mean is the same
    if scale == 0.0:  # the law alone: its training residual left in full (the calibrated baseline's variance)
        assert noise == pytest.approx(float(np.mean(model.cond_t ** 2)))
    if scale < 1.0:  # the unexplained residual is larger than the GP's noise here
        assert noise > 2.0 * se2


def test_unexplained_variance_follows_the_residual_scale():
    model = physics_gp(1.0, [trajectory(5)])
    x, y = training_pairs(model.features, trajectory(6), DT)
    model.predict_dist(x)  # fills c_r = 1's cache before the copy
    half = model.with_law(model.law, 0.3)
    v3 = half.predict_dist(x)[1]
    assert half.unexplained_var() > model.unexplained_var()  # not a stale cache of c_r = 1
    # what the variance is for: held-out one-step intervals of the scaled model still cover
    m3, _ = half.predict_dist(x)
    naive = half.predict_dist(x, noise=False)[1] + (0.02 * half.features.target_scale) ** 2
    assert coverage(m3, v3, y, 0.95) >= 0.9
    assert coverage(m3, naive, y, 0.95) < 0.9  # c_r²·var + σ_ε² alone would be over-confident


def test_batched_rollouts_match_the_single_rollout_and_are_seeded():
    model = physics_gp(0.5, [trajectory(7)])
    t = trajectory(8, rows=120)
    single = sampled_rollouts(model, t.leader_speed, t.leader_accel, DT, float(t.speed[0]), float(t.gap[0]),
                              float(t.accel[0]), samples=6, seed=11)
    batched = sampled_track_rollouts(model, [t], DT, samples=6, seed=11)[0]
    np.testing.assert_allclose(batched.speeds, single.speeds, atol=1e-12)
    short = trajectory(9, rows=50)
    a = sampled_track_rollouts(model, [t, short], DT, samples=6, seed=3)
    b = sampled_track_rollouts(model, [t, short], DT, samples=6, seed=3)
    assert [x.low.size for x in a] == [120, 50]
    np.testing.assert_array_equal(a[1].speeds, b[1].speeds)
    assert a[1].speeds[:, 0].tolist() == [short.speed[0]] * 6  # started from its own recorded state


def test_score_recorded_pools_segments_per_file():
    segs = [trajectory(10, rows=900, scenario="f", segment=0), trajectory(11, rows=300, scenario="f", segment=1)]
    data = ExperimentData("x", DT, {}, {"car": VehicleData("car", "", {"t~s0": trajectory(12)},
                                                            {"f~s0": segs[0], "f~s1": segs[1]})})
    model = PhysicsDriverModel(LAW, DT, residual_std=0.2)
    scores, bands = score_recorded({"calibrated": {"car": model}}, data, seed=1, samples=5)
    rec = scores["calibrated"]["car"]["f"]
    assert rec["one_step"]["points"] == 899 + 299
    assert rec["rollout"]["windows"] == 2 + 1  # 90 s → 60 + 30 (kept: ≥ window/2); 30 s → one
    assert 0.0 <= rec["rollout"]["inside_5_95"] <= 1.0 and rec["rollout"]["width_5_95"] > 0
    from federated.model.evaluation.uncertainty import residual_autocorrelation

    assert rec["rollout"]["rho"] == residual_autocorrelation(model, [[data.vehicles["car"].train["t~s0"]]])
    time, speed, low, mid, high = bands["calibrated"]["car"]["f"]
    assert time.size == speed.size == low.size == 900 and np.all(low <= high)
    again, _ = score_recorded({"calibrated": {"car": model}}, data, seed=1, samples=5)
    assert again == scores


def test_band_figures_draw_simulated_and_recorded_bands():
    from federated.report import uncertainty_figures

    t = trajectory(13, rows=200, scenario="sc")
    data = ExperimentData("x", DT, {}, {"car": VehicleData("car", "", {}, {"sc": t})})
    rel = {"one_step": {"points": 199, "reliability": {"0.5": 0.5, "0.95": 0.9}}}
    sim_band = (t.speed - 0.1, t.speed, t.speed + 0.1)  # simulated: drawn over data.vehicles[car].test
    rec_band = (t.time, t.speed, *sim_band)  # recorded: carries its own time and speed
    for band, name in ((sim_band, "sc"), (rec_band, "file")):
        pngs = uncertainty_figures.render_all(data, {"local": {"car": {name: rel}}}, {"local": {"car": {name: band}}}, True)
        assert set(pngs) == {"uncertainty/reliability.png", f"uncertainty/bands_{name}.png"}
        assert all(p.startswith(b"\x89PNG") for p in pngs.values())
