"""GP driver model: NLL against scipy at fixed θ, prediction, files, minibatch SGD."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from federated.model.features import make_feature_spec
from federated.model.gp.gaussian_process import GPSpec, conditioning_indices, scaled_nll
from federated.model.driver_model import load_model, save_model
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.gp.training import SGDSettings, sgd_steps


def _reference_nll(z, t, sigma_o, lengthscales, sigma_eps, weights=None):
    """−(1/n) log N(t; m, K) with K built by plain numpy loops (independent of the torch code)."""
    n = len(t)
    K = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            d = (z[i] - z[j]) / lengthscales
            K[i, j] = sigma_o**2 * math.exp(-0.5 * float(d @ d))
    K += (sigma_eps**2 + 1e-6) * np.eye(n)
    mean = np.zeros(n) if weights is None else weights[0] + z @ weights[1:]
    return -multivariate_normal(mean=mean, cov=K).logpdf(t) / n


@pytest.mark.parametrize("mean", ["zero", "linear"])
def test_nll_matches_scipy_at_fixed_theta(mean):
    rng = np.random.default_rng(3)
    z = rng.normal(size=(40, 3))
    t = np.sin(z[:, 0]) + 0.3 * z[:, 1] + 0.1 * rng.normal(size=40)
    sigma_o, ls, sigma_eps = 1.7, np.array([0.8, 1.9, 3.1]), 0.25
    w = np.array([0.2, -0.4, 0.9, 0.1])
    params = {
        "log_sigma_o": torch.tensor([math.log(sigma_o)], dtype=torch.float64),
        "log_lengthscale": torch.tensor(np.log(ls)),
        "log_sigma_eps": torch.tensor([math.log(sigma_eps)], dtype=torch.float64),
    }
    if mean == "linear":
        params["mean_weights"] = torch.tensor(w)
    ours = float(scaled_nll(params, torch.tensor(z), torch.tensor(t)))
    ref = _reference_nll(z, t, sigma_o, ls, sigma_eps, w if mean == "linear" else None)
    assert ours == pytest.approx(ref, rel=1e-10, abs=1e-10)


def test_predictor_matches_closed_form_posterior_mean():
    rng = np.random.default_rng(0)
    fs = make_feature_spec("paper")
    model = GPDriverModel(GPSpec(1, "linear"), fs)
    params = model.get_shared()
    params["mean_weights"] = np.array([0.3, 0.8])
    params["log_lengthscale"] = np.array([math.log(0.7)])
    model.set_shared(params)
    z = rng.normal(size=(30, 1))
    t = np.cos(z[:, 0])
    model.condition(z, t)
    zs = np.linspace(-2, 2, 7)[:, None]

    def k(a, b):
        return np.exp(-0.5 * (a - b.T) ** 2 / 0.7**2)

    K = k(z, z) + (0.1**2 + 1e-6) * np.eye(30)
    m = lambda x: 0.3 + 0.8 * x[:, 0]  # noqa: E731
    expected = m(zs) + k(zs, z) @ np.linalg.solve(K, t - m(z))
    np.testing.assert_allclose(model.predict_standardized(zs), expected, rtol=1e-9, atol=1e-10)
    # far from the data the prediction reverts to the prior mean
    assert model.predict_standardized(np.array([[40.0]]))[0] == pytest.approx(0.3 + 0.8 * 40.0)


def test_conditioning_set_is_capped_and_deterministic():
    idx = conditioning_indices(10_000, 512)
    assert len(idx) == 512 and idx[0] == 0 and idx[-1] == 9_999
    assert np.array_equal(idx, conditioning_indices(10_000, 512))
    assert np.array_equal(conditioning_indices(100, 512), np.arange(100))


def test_model_file_round_trip_with_weights_only(tmp_path):
    fs = make_feature_spec("dynamic")
    model = GPDriverModel(GPSpec(fs.dim, "linear"), fs)
    rng = np.random.default_rng(1)
    z, t = rng.normal(size=(50, fs.dim)), rng.normal(size=50)
    sgd_steps(model, z, t, 5, SGDSettings(batch_size=16), seed=4)
    model.condition(z, t)
    path = tmp_path / "m" / "v.pt"
    save_model(model, path)
    payload = torch.load(path, weights_only=True)
    assert set(payload["state_dict"]) >= {"log_sigma_o", "mean_weights", "cond_z", "cond_t"}
    loaded = load_model(path)
    x = np.array([[20.0, 0.5, 14.0, -0.3], [35.0, -1.0, 20.0, 0.2]])
    np.testing.assert_array_equal(loaded.predict(x), model.predict(x))
    a = loaded.accel_command(gap=x[:, 0], speed=x[:, 2], leader_speed=x[:, 2] + x[:, 1], accel=np.zeros(2), leader_accel=x[:, 3])
    np.testing.assert_allclose(a, model.predict(x))
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(Exception):
        load_model(tmp_path / "bad.pt")


def test_minibatch_sgd_is_seeded_and_lowers_the_loss():
    rng = np.random.default_rng(2)
    fs = make_feature_spec("paper")
    z = rng.uniform(-2, 2, size=(600, 1))
    t = 0.9 * z[:, 0] + 0.05 * rng.normal(size=600)

    def run(seed):
        m = GPDriverModel(GPSpec(1, "linear"), fs)
        losses = sgd_steps(m, z, t, 150, SGDSettings(lr=0.05, batch_size=64), seed=seed)
        return m.get_shared(), losses

    p1, l1 = run(11)
    p2, l2 = run(11)
    p3, _ = run(12)
    for k in p1:
        np.testing.assert_array_equal(p1[k], p2[k])
    assert any(not np.array_equal(p1[k], p3[k]) for k in p1)
    assert np.mean(l1[-20:]) < np.mean(l1[:5]) - 0.4
    assert p1["mean_weights"][1] == pytest.approx(0.9, abs=0.15)


def test_minibatch_indices_are_distinct_uniform_and_seeded():
    from federated.model.gp.training import minibatch_indices

    for n in (50, 5_000, 1_000_000):
        gen = torch.Generator().manual_seed(3)
        idx = minibatch_indices(n, 128 if n > 128 else 200, gen).numpy()
        assert len(np.unique(idx)) == len(idx) == min(n, 128 if n > 128 else 200)
        assert idx.min() >= 0 and idx.max() < n
        again = minibatch_indices(n, 128 if n > 128 else 200, torch.Generator().manual_seed(3)).numpy()
        np.testing.assert_array_equal(idx, again)
    # large-n path: every index equally likely (counts over many batches within 5 sigma)
    gen = torch.Generator().manual_seed(0)
    counts = np.bincount(np.concatenate([minibatch_indices(20_000, 128, gen).numpy() % 10 for _ in range(400)]), minlength=10)
    expected = 400 * 128 / 10
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected))
