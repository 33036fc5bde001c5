"""FedAvgM, FedAdam and FedYogi (federated.federation.strategies): the server's step along FedAvg's
pseudo-gradient Δ_t = Σ α_v θ_v − θ_t, its optimiser state kept across rounds, written out by hand here."""
from __future__ import annotations

import numpy as np
import pytest

from federated.federation.client import Reply
from federated.federation.strategies.fedadam import FedAdamOptions
from federated.federation.strategies.fedavgm import FedAvgMOptions
from federated.federation.strategy import weighted_mean

from pfl_fleet import fleet, norm, shifted, strategy, theta0


def replies(start, seed: int):
    rng = np.random.default_rng(seed)
    return [Reply(f"v{i}", {k: v + 0.05 * rng.normal(size=v.shape) for k, v in start.items()}, 10 + 5 * i,
                  {"loss_at_global": 1.0}) for i in range(3)]


def two_rounds(method: str, **options):
    s = strategy(method, **options)
    theta, out = theta0(), []
    for r in range(2):
        got = replies(theta, r)
        new = s.aggregate(got, start=theta, round_index=r)
        out.append((theta, weighted_mean(got, theta), new))
        theta = new
    return out


def test_fedavgm_is_momentum_on_the_pseudo_gradient():
    lr, beta = 0.7, 0.5
    (t0, mean0, new0), (t1, mean1, new1) = two_rounds("fedavgm", server_lr=lr, momentum=beta)
    m0 = {k: mean0[k] - t0[k] for k in t0}
    m1 = {k: beta * m0[k] + mean1[k] - t1[k] for k in t0}
    for k in t0:
        np.testing.assert_allclose(new0[k], t0[k] + lr * m0[k], rtol=1e-12)
        np.testing.assert_allclose(new1[k], t1[k] + lr * m1[k], rtol=1e-12)


def test_fedavgm_with_step_one_and_no_momentum_is_fedavg():
    (t0, mean0, new0), _ = two_rounds("fedavgm", server_lr=1.0, momentum=0.0)
    for k in t0:
        np.testing.assert_allclose(new0[k], mean0[k], rtol=1e-12)


@pytest.mark.parametrize("method", ["fedadam", "fedyogi"])
def test_adaptive_server_steps_follow_reddi_et_al(method):
    lr, b1, b2, tau = 0.1, 0.8, 0.9, 1e-2
    rounds = two_rounds(method, server_lr=lr, beta1=b1, beta2=b2, tau=tau)
    m = {k: np.zeros_like(v) for k, v in rounds[0][0].items()}
    v = {k: np.full_like(x, tau ** 2) for k, x in rounds[0][0].items()}
    for theta, mean, new in rounds:
        for k in theta:
            d = mean[k] - theta[k]
            m[k] = b1 * m[k] + (1 - b1) * d
            v[k] = b2 * v[k] + (1 - b2) * d ** 2 if method == "fedadam" else v[k] - (1 - b2) * d ** 2 * np.sign(v[k] - d ** 2)
            np.testing.assert_allclose(new[k], theta[k] + lr * m[k] / (np.sqrt(v[k]) + tau), rtol=1e-12)


def test_yogi_and_adam_differ_and_the_server_step_stays_in_the_box():
    adam, yogi = two_rounds("fedadam", server_lr=50.0), two_rounds("fedyogi", server_lr=50.0)
    assert norm(adam[1][2], yogi[1][2]) > 0
    bounds = fleet(1)[0].model.param_bounds()
    for _, _, new in adam:
        for k, (lo, hi) in bounds.items():
            assert np.all(new[k] >= lo) and np.all(new[k] <= hi)


def test_the_vehicles_run_fedavgs_local_steps():
    s, plain = strategy("fedadam"), strategy("federated")
    a, _ = s.update(fleet(), shifted(), 0, s.configure(0, shifted()), {})
    b, _ = plain.update(fleet(), shifted(), 0, {}, {})
    for x, y in zip(a, b):
        assert norm(x.params, y.params) == 0.0


@pytest.mark.parametrize("options, key", [(dict(server_lr=0.0), "server_lr"), (dict(momentum=1.0), "momentum"),
                                          (dict(momentum=-0.1), "momentum")])
def test_fedavgm_refuses_options_out_of_domain(options, key):
    with pytest.raises(ValueError, match=f"^{key}: must be"):
        FedAvgMOptions(**options)


@pytest.mark.parametrize("options, key", [(dict(tau=0.0), "tau"), (dict(beta1=1.0), "beta1"),
                                          (dict(beta2=float("nan")), "beta2"), (dict(server_lr=True), "server_lr")])
def test_fedadam_refuses_options_out_of_domain(options, key):
    with pytest.raises(ValueError, match=f"^{key}: must be"):
        FedAdamOptions(**options)
