"""APFL (federated.federation.strategies.apfl) and its ``mix`` personalization: α learned per vehicle by a
gradient step on the mixed predictive mean's squared error, the mixture's two moments, its model file."""
from __future__ import annotations

import numpy as np
import pytest

from federated.federation.client import Reply
from federated.federation.strategies.apfl import APFLOptions, held_out_means
from federated.federation.strategies.mix import Mix
from federated.model.driver_model import load_model, save_model
from federated.model.kinds.gp_mixture import ALPHA, GPMixture

from pfl_fleet import fleet, norm, shifted, strategy


def test_alpha_takes_one_projected_gradient_step_of_the_mixtures_squared_error():
    a0, lr = 0.4, 0.7
    s, theta = strategy("apfl", alpha=a0, alpha_lr=lr), shifted()
    clients = fleet()
    replies, states = s.update(clients, theta, 0, s.configure(0, theta), {})
    plain, _ = strategy("federated").update(clients, theta, 0, {}, {})
    for client, reply, fed in zip(clients, replies, plain):
        assert norm(reply.params, fed.params) == 0.0  # the global part is FedAvg's
        own = {k: v for k, v in states[client.vehicle].items() if k != ALPHA}
        mu_p, mu_g, t = held_out_means(client, own, theta)
        grad = np.mean((a0 * mu_p + (1 - a0) * mu_g - t) * (mu_p - mu_g))
        np.testing.assert_allclose(states[client.vehicle][ALPHA], [np.clip(a0 - lr * grad, 0, 1)], rtol=1e-12)
    # the next round starts from the vehicle's own α and personal model
    _, later = s.update(clients, theta, 1, s.configure(1, theta), states)
    assert any(later[c.vehicle][ALPHA][0] != states[c.vehicle][ALPHA][0] for c in clients)


def test_a_vehicle_whose_data_the_global_model_misses_leans_on_its_own_model():
    """Two groups of opposite targets: after a few rounds θ̂ is a compromise; every vehicle's α rises above its start."""
    s, clients = strategy("apfl", alpha=0.5, alpha_lr=2.0), fleet()
    theta, states = s.initial(clients[0].model.get_shared()), {}
    for r in range(3):
        replies, states = s.update(clients, theta, r, s.configure(r, theta), states)
        theta = s.aggregate(replies, start=theta, round_index=r)
    assert all(states[c.vehicle][ALPHA][0] > 0.5 for c in clients)


def test_the_mixture_predicts_the_two_moments_and_its_file_round_trips(tmp_path):
    s, theta, clients = strategy("apfl"), shifted(), fleet(1)
    _, states = s.update(clients, theta, 0, s.configure(0, theta), {})
    model = Mix().personalize(clients, theta, {}, states)[0]
    assert isinstance(model, GPMixture) and model.alpha == states["v0"][ALPHA][0]
    x = np.column_stack([np.linspace(5, 15, 7), np.zeros(7), np.linspace(5, 15, 7), np.zeros(7), np.zeros(7)])[:, :model.features.dim]
    mp, vp = model.personal.predict_dist(x)
    mg, vg = model.global_.predict_dist(x)
    mean, var = model.predict_dist(x)
    a = model.alpha
    np.testing.assert_allclose(mean, a * mp + (1 - a) * mg, rtol=1e-12)
    np.testing.assert_allclose(var, a * vp + (1 - a) * vg + a * (1 - a) * (mp - mg) ** 2, rtol=1e-9)
    save_model(model, tmp_path / "m.pt", {"method": "apfl"})
    back = load_model(tmp_path / "m.pt")
    np.testing.assert_allclose(back.predict_dist(x)[0], mean, rtol=1e-12)
    # what a Flower node sends back is the mixture's record: the strategy accepts it, the method rebuilds the model
    reply = Reply("v0", model.get_shared(), clients[0].num_examples)
    assert s.check(reply) is None
    np.testing.assert_allclose(Mix().model_from(clients[0], reply.params).predict_dist(x)[0], mean, rtol=1e-12)
    assert s.check(Reply("v0", {**model.get_shared(), ALPHA: np.array([1.5])}, 5)) is not None


@pytest.mark.parametrize("options, key", [(dict(alpha=1.5), "alpha"), (dict(alpha=-0.1), "alpha"),
                                          (dict(alpha_lr=-1.0), "alpha_lr")])
def test_options_out_of_domain_are_refused(options, key):
    with pytest.raises(ValueError, match=f"^{key}: must be"):
        APFLOptions(**options)
