"""Ditto and pFedMe (federated.federation.strategies): the personal model each vehicle keeps between rounds,
checked against autograd minibatch SGD on the defining objective written out by hand (as tests/test_fedprox.py),
and the ``personal`` personalization that hands it to the method."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from federated.federation.strategies.ditto import DittoOptions
from federated.federation.strategies.personal import Personal
from federated.federation.strategies.pfedme import PFedMeOptions
from federated.model.gp.gaussian_process import scaled_nll
from federated.model.gp.training import sgd_steps
from federated.model.kinds.gp_driver import GPDriverModel

from pfl_fleet import FEATURES, SETTINGS, fleet, norm, shifted, strategy


def by_hand(client, start, anchor, weight, steps, seed):
    """sgd_steps through autograd on L(θ) + weight·‖θ − anchor‖², from ``start``."""
    model = GPDriverModel(client.model.spec, FEATURES)
    model.set_shared(start)

    def loss(params, z, t):
        penalty = sum(((params[k] - torch.as_tensor(anchor[k])) ** 2).sum() for k in params)
        return scaled_nll(params, z, t, model.mean, model.kernel) + weight * penalty

    model.loss = loss
    model.nll_targets = None  # not fleet-batchable: autograd on this loss
    sgd_steps(model, client.z, client.t, steps, SETTINGS.sgd, seed)
    return model.get_shared()


def assert_close(a, b):
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-12)


def test_dittos_personal_model_minimises_the_loss_plus_half_lambda_squared_distance():
    lam, s = 0.8, strategy("ditto", lam=0.8)
    theta = shifted()
    replies, states = s.update(fleet(), theta, 0, s.configure(0, theta), {})
    theta1 = shifted(by=0.1)
    _, states1 = s.update(fleet(), theta1, 1, s.configure(1, theta1), copy.deepcopy(states))
    plain, _ = strategy("federated").update(fleet(), theta, 0, {}, {})
    for client, reply, fed in zip(fleet(), replies, plain):
        assert norm(reply.params, fed.params) == 0.0  # the global part is FedAvg's
        first = by_hand(client, theta, theta, lam / 2, SETTINGS.local_steps, client._seed(0, "personal"))
        assert_close(states[client.vehicle], first)
        # round 1 starts from the vehicle's own v of round 0, pulled toward the new θ̂
        assert_close(states1[client.vehicle], by_hand(client, first, theta1, lam / 2, SETTINGS.local_steps,
                                                      client._seed(1, "personal")))


def test_a_larger_lambda_keeps_the_personal_model_nearer_the_global_one():
    theta = shifted()

    def distance(lam):
        s = strategy("ditto", lam=lam)
        _, states = s.update(fleet(), theta, 0, s.configure(0, theta), {})
        return np.mean([norm(p, theta) for p in states.values()])
    assert distance(10.0) < distance(1.0) < distance(0.0)  # (SGD at lr 0.05 is stable up to lam = 20)


def test_the_personal_personalization_reads_the_state_and_falls_back_to_theta():
    s, theta = strategy("ditto"), shifted()
    clients = fleet()
    _, states = s.update(clients, theta, 0, s.configure(0, theta), {})
    states.pop("v3")
    models = Personal().personalize(clients, theta, {}, states)
    for client, model in zip(clients[:3], models[:3]):
        assert norm(model.get_shared(), states[client.vehicle]) == 0.0 and model.cond_z is not None
    assert norm(models[3].get_shared(), theta) == 0.0


def test_pfedme_follows_its_outer_and_inner_steps():
    lam, inner, beta = 2.0, 3, 0.6
    s, theta = strategy("pfedme", lam=lam, inner_steps=inner, beta=beta), shifted()
    clients = fleet()
    replies, states = s.update(clients, theta, 0, s.configure(0, theta), {})
    for client, reply in zip(clients, replies):
        w, personal = dict(theta), dict(theta)
        box = client.model.train_box()
        for r in range(SETTINGS.local_steps // inner):
            personal = by_hand(client, personal, w, lam / 2, inner, client._seed(0, f"pfedme{r}"))
            w = {k: np.clip(w[k] - SETTINGS.sgd.lr * lam * (w[k] - personal[k]), *box[k]) for k in w}
        assert_close(reply.params, w)
        assert_close(states[client.vehicle], personal)
    mean = strategy("federated").aggregate(replies)
    new = s.aggregate(replies, start=theta)
    for k in theta:
        np.testing.assert_allclose(new[k], (1 - beta) * theta[k] + beta * mean[k], rtol=1e-12)


@pytest.mark.parametrize("make, key", [(lambda: DittoOptions(lam=-0.1), "lam"), (lambda: PFedMeOptions(lam=-1.0), "lam"),
                                       (lambda: PFedMeOptions(inner_steps=0), "inner_steps"),
                                       (lambda: PFedMeOptions(beta=0.0), "beta"), (lambda: PFedMeOptions(beta=1.5), "beta")])
def test_options_out_of_domain_are_refused(make, key):
    with pytest.raises(ValueError, match=f"^{key}: must be"):
        make()
