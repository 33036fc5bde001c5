"""FedProx (federated.federation.strategies.fedprox): the proximal term is (μ/2)·‖θ − θ_t‖², squared, on the
fleet-batched path; μ = 0 is FedAvg; a larger μ keeps the vehicles nearer the round's θ̂."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from federated import registry
from federated.config import FederatedConfig
from federated.federation.builders import make_strategy
from federated.federation.client import ClientSettings, VehicleClient
from federated.federation.inprocess import run_inprocess
from federated.federation.strategies.fedavg import FedAvg
from federated.federation.strategies.fedprox import FedProx, FedProxOptions
from federated.model.features import make_feature_spec
from federated.model.gp.gaussian_process import GPSpec, scaled_nll
from federated.model.gp.training import SGDSettings, sgd_steps
from federated.model.kinds.gp_driver import GPDriverModel

FEATURES = make_feature_spec("dynamic")
SETTINGS = ClientSettings(local_steps=6, sgd=SGDSettings(lr=0.05, batch_size=16, optimizer="sgd"), seed=4)


def clients(n: int = 3) -> list[VehicleClient]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        z = rng.normal(size=(60, FEATURES.dim))
        t = np.sin(z[:, 0] * (1 + i)) + 0.1 * rng.normal(size=60)
        out.append(VehicleClient(f"v{i}", GPDriverModel(GPSpec(FEATURES.dim, "linear", 32), FEATURES), z, t, SETTINGS))
    return out


def start() -> dict[str, np.ndarray]:
    """A θ̂ away from θ₀, so the proximal term matters from the first step on."""
    params = clients(1)[0].model.get_shared()
    return {k: v + 0.3 for k, v in params.items()}


def fedprox(mu: float) -> FedProx:
    template = clients(1)[0].model
    return FedProx(template.get_shared(), template.param_bounds(), options=FedProxOptions(mu=mu))


def test_the_proximal_term_is_half_mu_times_the_squared_norm():
    """The batched FedProx update equals autograd minibatch SGD on L(θ) + (μ/2)·‖θ − θ̂‖² written out by hand."""
    mu, theta_hat = 0.7, start()
    replies, _ = fedprox(mu).update(clients(), theta_hat, 0, {"mu": mu}, {})
    for client, reply in zip(clients(), replies):
        model = GPDriverModel(client.model.spec, FEATURES)
        model.set_shared(theta_hat)

        def loss(params, z, t):
            penalty = sum(((params[k] - torch.as_tensor(theta_hat[k])) ** 2).sum() for k in params)
            return scaled_nll(params, z, t) + 0.5 * mu * penalty

        model.loss = loss
        model.nll_targets = None  # not fleet-batchable: sgd_steps differentiates this loss by autograd
        sgd_steps(model, client.z, client.t, SETTINGS.local_steps, SETTINGS.sgd, client._seed(0, "fit"))
        for k, v in model.get_shared().items():
            np.testing.assert_allclose(reply.params[k], v, rtol=1e-9, atol=1e-12)


def test_mu_zero_is_fedavg_and_a_larger_mu_stays_nearer():
    theta_hat = start()
    plain, _ = FedAvg(theta_hat, clients(1)[0].model.param_bounds()).update(clients(), theta_hat, 0, {}, {})
    zero, _ = fedprox(0.0).update(clients(), theta_hat, 0, {"mu": 0.0}, {})
    for a, b in zip(plain, zero):
        for k in a.params:
            np.testing.assert_allclose(b.params[k], a.params[k], rtol=1e-12, atol=0)  # μ = 0: FedAvg's steps (another call)

    def drift(mu):
        replies, _ = fedprox(mu).update(clients(), theta_hat, 0, {"mu": mu}, {})
        return np.mean([np.sqrt(sum(np.sum((r.params[k] - theta_hat[k]) ** 2) for k in r.params)) for r in replies])
    assert drift(10.0) < drift(1.0) < drift(0.0)


def test_mu_travels_as_the_rounds_instruction_and_the_federation_runs():
    strategy = make_strategy(clients(1)[0].model, FederatedConfig(), 3,
                             registry.with_options(registry.method("fedprox"), mu=0.2))
    assert isinstance(strategy, FedProx) and strategy.configure(0, start()) == {"mu": 0.2}
    result = run_inprocess(clients(), clients(1)[0].model.get_shared(), strategy, 2, progress=False)
    assert len(result.history) == 2 and all(r.replied == ["v0", "v1", "v2"] for r in result.history)


@pytest.mark.parametrize("mu", [-0.1, float("nan"), "big", True])
def test_a_bad_mu_is_refused(mu):
    with pytest.raises(ValueError, match="mu: must be a finite number >= 0"):
        FedProxOptions(mu=mu)
