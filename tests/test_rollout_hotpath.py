"""The rollout hot path's fast forms equal the plain expressions they replaced, to rounding (another
kernel order may differ by an ulp on another CPU); the elementwise input assembly exactly."""
from __future__ import annotations

import math

import numpy as np
import torch

from sim.datasets.trace import Trace
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.features import inputs_from_state, make_feature_spec
from federated.model.gp.gaussian_process import GPPredictor, GPSpec
from federated.model.evaluation.sampled_rollout import ar1_noise, sampled_track_rollouts, step_inputs
from tests.numerics import assert_close


def _plain_mean_and_variance(gp: GPPredictor, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The former out-of-place torch expression of ``GPPredictor.mean_and_variance`` (latent)."""
    rbf = gp.cross  # the RBF kernel against the conditioning set
    inv_l, cond_t, cond_sq, alpha = (torch.from_numpy(np.ascontiguousarray(a)) for a in
                                     (rbf.inv_l, rbf.cond_scaled.T, rbf.cond_sq, gp.alpha))
    a = torch.from_numpy(z) * inv_l
    sq = (a * a).sum(-1)[:, None] + cond_sq[None, :] - 2.0 * (a @ cond_t)
    k = rbf.variance * torch.exp(-0.5 * sq.clamp_min(0.0))
    v = torch.linalg.solve_triangular(gp.chol, k.T, upper=False)
    return gp.mean(z) + (k @ alpha).numpy(), (rbf.variance - (v * v).sum(0)).clamp_min(0.0).numpy()


def _gp(seed: int = 0, n: int = 80, dim: int = 5) -> GPPredictor:
    rng = np.random.default_rng(seed)
    params = {"log_sigma_o": np.array([math.log(1.3)]), "log_lengthscale": np.log(rng.uniform(0.5, 2.0, dim)),
              "log_sigma_eps": np.array([math.log(0.1)]), "mean_weights": rng.normal(0, 0.5, dim + 1)}
    z = rng.uniform(-2, 2, (n, dim))
    return GPPredictor(params, z, np.sin(z[:, 0]) + 0.1 * rng.standard_normal(n))


def test_in_place_kernel_and_variance_equal_the_plain_expression():
    gp = _gp()
    for rows in (1, 7, 40, 333):
        z = np.random.default_rng(rows).uniform(-3, 3, (rows, 5))
        mean, latent = gp.mean_and_variance(z, noise=False)
        ref_mean, ref_latent = _plain_mean_and_variance(gp, z)
        assert_close(mean, ref_mean)
        assert_close(latent, ref_latent)
        assert_close(gp.mean_and_variance(z)[1], ref_latent + gp.noise_var)
    far = np.full((3, 5), 50.0)  # k* = 0: the clip at 0 and σ_o² exactly
    assert_close(gp.mean_and_variance(far, noise=False)[1], _plain_mean_and_variance(gp, far)[1])


def test_step_inputs_equal_inputs_from_state_for_any_column_order():
    rng = np.random.default_rng(3)
    state = {k: rng.normal(10, 5, 12) for k in ("gap", "speed", "leader_speed", "accel", "leader_accel")}
    for inputs in (("gap", "dv", "speed", "leader_accel"), ("gap", "dv", "speed", "leader_accel", "accel"),
                   ("leader_speed",), ("accel", "leader_speed", "dv")):
        spec = make_feature_spec("dynamic", inputs)
        np.testing.assert_array_equal(step_inputs(inputs, **state), inputs_from_state(spec, **state))
        one_leader = {**state, "leader_speed": state["leader_speed"][0], "leader_accel": state["leader_accel"][0]}
        np.testing.assert_array_equal(
            step_inputs(inputs, **one_leader),
            inputs_from_state(spec, **{**one_leader, "leader_speed": np.full(12, one_leader["leader_speed"]),
                                       "leader_accel": np.full(12, one_leader["leader_accel"])}))


def _track(steps: int, seed: int) -> Trace:
    rng = np.random.default_rng(seed)
    vl = 15 + 3 * np.sin(np.arange(steps) * 0.02) + rng.normal(0, 0.05, steps)
    al = np.gradient(vl, 0.1)
    speed = vl - 0.5 + rng.normal(0, 0.1, steps)
    return Trace("car", f"s{seed}", 0.1, np.arange(steps) * 0.1, vl, al, speed, np.gradient(speed, 0.1),
                      25 + rng.normal(0, 1, steps), 0)


def test_batched_gp_rollouts_equal_the_plain_loop():
    features = make_feature_spec("dynamic", ("gap", "dv", "speed", "leader_accel", "accel"))
    model = GPDriverModel(GPSpec(features.dim, "linear", cond_cap=64), features)
    rng = np.random.default_rng(1)
    z = rng.uniform(-1, 1, (200, features.dim))
    model.condition(z, 0.3 * z[:, 1] - 0.2 * z[:, 0] + 0.05 * rng.standard_normal(200))
    tracks, S, rho = [_track(90, 1), _track(61, 2)], 6, 0.9  # unequal lengths: the padded batch
    bands = sampled_track_rollouts(model, tracks, 0.1, samples=S, seed=4, rho=rho)
    # the loop as it was written before the hot-path changes: inputs_from_state, out-of-place updates
    T, n = 90, len(tracks) * S
    pad = lambda name: np.repeat(np.column_stack([np.concatenate([getattr(t, name), np.full(T - t.speed.size,
                                 getattr(t, name)[-1])]) for t in tracks]), S, axis=1)
    vl, al = pad("leader_speed"), pad("leader_accel")
    eps = ar1_noise(np.random.default_rng(4), T - 1, n, rho)
    v, g = np.empty((T, n)), np.empty((T, n))
    v[0] = np.repeat([t.speed[0] for t in tracks], S)
    g[0] = np.repeat([t.gap[0] for t in tracks], S)
    a_prev = np.repeat([t.accel[0] for t in tracks], S)
    for k in range(T - 1):
        x = inputs_from_state(features, gap=g[k], speed=v[k], leader_speed=vl[k], accel=a_prev, leader_accel=al[k])
        zk = features.standardize_x(x)
        m, lat = _plain_mean_and_variance(model.predictor(), zk)
        mean, var = features.unstandardize_y(m), (lat + model.predictor().noise_var) * features.target_scale ** 2
        v_next = np.maximum(0.0, v[k] + (mean + np.sqrt(var) * eps[k]) * 0.1)
        a_prev = (v_next - v[k]) / 0.1
        g[k + 1] = g[k] + 0.1 * ((vl[k] + vl[k + 1]) - (v[k] + v_next)) / 2.0
        v[k + 1] = v_next
    for j, (t, band) in enumerate(zip(tracks, bands)):
        assert_close(band.speeds, v[: t.speed.size, j * S:(j + 1) * S].T)
