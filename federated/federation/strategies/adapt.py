"""Per-FedAvg's personalization: θ̂ after one gradient step on the vehicle's own data.

    θ_v = θ̂ − a·∇L_v(θ̂; S_v)

S_v: the vehicle's fixed, evenly spaced subset of ≤ b training points (b = ``[federated]
batch_size``, the size Per-FedAvg's meta steps adapted on), projected onto the family's training
box, then conditioned on the vehicle's data. ``alpha`` a: the same option as Per-FedAvg's.
"""
from __future__ import annotations

import torch

from federated.federation.strategies.perfedavg import (PerFedAvgOptions, projected, tensors, differentiable_problem,
                                                       loss_gradient)
from federated.federation.strategies.personal import started
from federated.federation.strategy import Personalization
from federated.model.gp.gaussian_process import DTYPE, conditioning_indices
from federated.model.gp.training import single_threaded


class Adapt(Personalization):
    """One adaptation step from θ̂ (see the module docstring)."""

    name = "adapt"
    standalone = True
    Options = PerFedAvgOptions

    @classmethod
    def problem(cls, family, setup, options):
        return differentiable_problem(cls, family)

    def personalize(self, clients, params, instructions, states) -> list:
        alpha = float(self.options.alpha)
        out = []
        with single_threaded():
            for client in clients:
                model = started([client], [params])[0]
                idx = conditioning_indices(client.num_examples, client.settings.sgd.batch_size)
                theta = tensors(params)
                grad = loss_gradient(model, theta, torch.as_tensor(client.z[idx], dtype=DTYPE),
                                     torch.as_tensor(client.t[idx], dtype=DTYPE))
                moved = projected({k: theta[k] - alpha * grad[k] for k in theta}, model.train_box())
                out.append(client.conditioned({k: v.detach().numpy().copy() for k, v in moved.items()}))
        return out
