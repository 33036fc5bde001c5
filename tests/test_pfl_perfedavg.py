"""Per-FedAvg (federated.federation.strategies.perfedavg) and its ``adapt`` personalization: the MAML step
θ ← θ − b·(I − a·H)·∇L(θ − a·∇L(θ)) checked with the full Hessian (torch.autograd.functional.hessian), and the
one adaptation step from θ̂."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from federated.federation.strategies.adapt import Adapt
from federated.federation.strategies.perfedavg import PerFedAvgOptions
from federated.model.gp.gaussian_process import DTYPE, conditioning_indices
from federated.model.gp.training import minibatch_schedule

from pfl_fleet import SETTINGS, fleet, norm, shifted, strategy


def flat_loss(model, names, shapes, z, t):
    def f(x):
        parts, at = {}, 0
        for k in names:
            size = int(np.prod(shapes[k]))
            parts[k] = x[at:at + size].reshape(shapes[k])
            at += size
        return model.loss(parts, z, t)
    return f


def by_hand(client, theta, steps, alpha, beta, seed):
    model = client.model
    names = sorted(theta)
    shapes = {k: np.shape(theta[k]) for k in names}
    box = model.train_box()
    x = torch.tensor(np.concatenate([np.ravel(theta[k]) for k in names]), dtype=DTYPE)
    lo = torch.tensor(np.concatenate([np.full(np.size(theta[k]), box[k][0]) for k in names]), dtype=DTYPE)
    hi = torch.tensor(np.concatenate([np.full(np.size(theta[k]), box[k][1]) for k in names]), dtype=DTYPE)
    z, t = torch.as_tensor(client.z, dtype=DTYPE), torch.as_tensor(client.t, dtype=DTYPE)
    n = len(t)
    schedule = minibatch_schedule(n, min(SETTINGS.sgd.batch_size, n), 3 * steps, torch.Generator().manual_seed(seed))
    for s in range(steps):
        d1, d2, d3 = schedule[3 * s: 3 * s + 3]
        f1, f2, f3 = (flat_loss(model, names, shapes, z[d], t[d]) for d in (d1, d2, d3))
        g1 = torch.autograd.functional.jacobian(f1, x)
        adapted = torch.clamp(x - alpha * g1, lo, hi)
        g2 = torch.autograd.functional.jacobian(f2, adapted)
        hessian = torch.autograd.functional.hessian(f3, x)
        x = torch.clamp(x - beta * (torch.eye(len(x), dtype=DTYPE) - alpha * hessian) @ g2, lo, hi)
    out, at = {}, 0
    for k in names:
        size = int(np.prod(shapes[k]))
        out[k] = x[at:at + size].reshape(shapes[k]).numpy()
        at += size
    return out


def test_the_meta_step_uses_the_exact_hessian():
    alpha, beta = 0.2, 0.1
    s, theta = strategy("perfedavg", alpha=alpha, beta=beta), shifted()
    clients = fleet(2)
    replies, _ = s.update(clients, theta, 0, s.configure(0, theta), {})
    for client, reply in zip(clients, replies):
        want = by_hand(client, theta, SETTINGS.local_steps, alpha, beta, client._seed(0, "meta"))
        for k in want:
            np.testing.assert_allclose(reply.params[k], want[k], rtol=1e-9, atol=1e-12)
    # a = 0 drops the Hessian: plain minibatch SGD on the D' batches with step b
    zero, _ = strategy("perfedavg", alpha=0.0, beta=beta).update(clients, theta, 0, {"alpha": 0.0, "beta": beta}, {})
    assert all(norm(r.params, z.params) > 1e-6 for r, z in zip(replies, zero))


def test_adapt_is_one_gradient_step_from_theta_on_the_vehicles_subset():
    alpha, theta = 0.3, shifted()
    clients = fleet(2)
    models = Adapt(PerFedAvgOptions(alpha=alpha)).personalize(clients, theta, {}, {})
    for client, model in zip(clients, models):
        idx = conditioning_indices(client.num_examples, SETTINGS.sgd.batch_size)
        params = {k: torch.tensor(v, dtype=DTYPE, requires_grad=True) for k, v in theta.items()}
        loss = client.model.loss(params, torch.as_tensor(client.z[idx]), torch.as_tensor(client.t[idx]))
        loss.backward()
        box = client.model.train_box()
        for k, v in model.get_shared().items():
            np.testing.assert_allclose(v, np.clip(theta[k] - alpha * params[k].grad.numpy(), *box[k]), rtol=1e-12)
        assert model.cond_z is not None


def test_the_federation_key_keeps_alpha_shared_by_the_strategy_and_its_personalization():
    from federated import registry
    a = registry.with_options(registry.method("perfedavg"), alpha=0.1).federation
    b = registry.with_options(registry.method("perfedavg"), alpha=0.01).federation
    assert a != b


@pytest.mark.parametrize("options, key", [(dict(alpha=-0.1), "alpha"), (dict(beta=0.0), "beta")])
def test_options_out_of_domain_are_refused(options, key):
    with pytest.raises(ValueError, match=f"^{key}: must be"):
        PerFedAvgOptions(**options)
