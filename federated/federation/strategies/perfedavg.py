"""Per-FedAvg (Fallah et al. 2020): a global model that adapts to a vehicle in one local step (MAML).

The fleet minimises Σ_v α_v F_v(θ) with F_v(θ) = L_v(θ − a·∇L_v(θ)). Each of vehicle v's U
local steps draws three minibatches D, D', D'' of its own data (seeded as the family's
steps, one schedule of 3U) and takes

    θ' = θ − a·∇L_v(θ; D)
    θ ← θ − b·(I − a·∇²L_v(θ; D''))·∇L_v(θ'; D')

with the exact Hessian-vector product (autograd through the learner's ``loss``; a GP has a
dozen shared parameters), θ and θ' projected onto the family's training box. The server
averages as FedAvg; the method's model of a vehicle is θ̂ after one step a·∇L_v on its own data
(the ``adapt`` personalization). ``alpha`` a ≥ 0 (the adaptation step), ``beta`` b > 0 (the
meta step; default ``[federated] lr``). Second derivatives are not in the fleet-batched
closed-form steps, so each vehicle runs alone, through autograd (docs/benchmarks.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from federated.federation.client import Reply
from federated.federation.strategies.domain import number
from federated.federation.strategies.fedavg import FedAvg
from federated.federation.strategies.personal import each_or_alone, started
from federated.model.families.protocol import Family
from federated.model.gp.gaussian_process import DTYPE
from federated.model.gp.training import minibatch_schedule, single_threaded


@dataclass(frozen=True)
class PerFedAvgOptions:
    """``alpha``: the adaptation step a ≥ 0; ``beta``: the meta step b > 0 (None: ``[federated] lr``)."""

    alpha: float | str = 0.01
    beta: float | None = None

    def __post_init__(self):
        number("alpha", self.alpha, 0.0, folds=True)
        if self.beta is not None:
            number("beta", self.beta, 0.0, above=True)


def differentiable_problem(cls, family) -> str | None:
    """Why ``cls`` (a strategy or personalization) cannot differentiate ``family``'s learners' loss."""
    if type(family).train is not Family.train:
        return (f"{cls.name} differentiates the learner's loss twice, and family {family.name!r} trains otherwise "
                f"than by minibatch steps on a differentiable loss")
    return None


def tensors(params) -> dict[str, torch.Tensor]:
    return {k: torch.tensor(np.asarray(v, dtype=np.float64), dtype=DTYPE, requires_grad=True) for k, v in params.items()}


def projected(params: dict[str, torch.Tensor], box) -> dict[str, torch.Tensor]:
    return {k: (v.clamp(*box[k]) if k in box else v).detach().requires_grad_(True) for k, v in params.items()}


def loss_gradient(model, params: dict[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor,
                  create_graph: bool = False) -> dict[str, torch.Tensor]:
    """∇ of the learner's loss at ``params`` on (z, t)."""
    names = sorted(params)
    grads = torch.autograd.grad(model.loss(params, z, t), [params[k] for k in names], create_graph=create_graph)
    return dict(zip(names, grads))


@single_threaded()
def meta_steps(model, z: np.ndarray, t: np.ndarray, steps: int, batch_size: int, seed: int, alpha: float,
               beta: float) -> dict[str, np.ndarray]:
    """Per-FedAvg's ``steps`` local steps of ``model`` (from its parameters) on its (z, t); the new record."""
    zt, tt = torch.as_tensor(z, dtype=DTYPE), torch.as_tensor(t, dtype=DTYPE)
    n = len(tt)
    schedule = minibatch_schedule(n, min(batch_size, n), 3 * steps, torch.Generator().manual_seed(seed))
    box = model.train_box()
    theta = tensors(model.get_shared())
    for s in range(steps):
        d1, d2, d3 = schedule[3 * s], schedule[3 * s + 1], schedule[3 * s + 2]
        g1 = loss_gradient(model, theta, zt[d1], tt[d1])
        adapted = projected({k: theta[k] - alpha * g1[k] for k in theta}, box)
        g2 = {k: g.detach() for k, g in loss_gradient(model, adapted, zt[d2], tt[d2]).items()}
        g3 = loss_gradient(model, theta, zt[d3], tt[d3], create_graph=True)
        names = sorted(theta)
        hv = dict(zip(names, torch.autograd.grad(sum((g3[k] * g2[k]).sum() for k in names), [theta[k] for k in names])))
        theta = projected({k: theta[k] - beta * (g2[k] - alpha * hv[k]) for k in theta}, box)
        if not all(bool(torch.isfinite(v).all()) for v in theta.values()):
            raise FloatingPointError(f"non-finite parameters at meta step {s}")
    return {k: v.detach().numpy().copy() for k, v in theta.items()}


class PerFedAvg(FedAvg):
    """Per-FedAvg's vehicles (MAML steps), FedAvg's server (see the module docstring)."""

    name = "perfedavg"
    grid = {"alpha": (0.001, 0.01, 0.1)}
    Options = PerFedAvgOptions

    @classmethod
    def problem(cls, family, setup, options):
        return differentiable_problem(cls, family)

    def configure(self, round_index, params) -> dict:
        beta = self.options.beta
        return {"alpha": float(self.options.alpha), **({} if beta is None else {"beta": float(beta)})}

    def update(self, clients, params, round_index, instructions, states):
        alpha = float(instructions["alpha"])

        def work(group):
            losses = group[0].family.losses(started(group, [params] * len(group)), [c.z for c in group],
                                            [c.t for c in group], group[0].settings.eval_cap, [c.vehicle for c in group])
            out = []
            for client, at_global in zip(group, losses):
                s = client.settings
                beta = float(instructions.get("beta", s.sgd.lr))
                model = started([client], [params])[0]
                theta = meta_steps(model, client.z, client.t, s.local_steps, s.sgd.batch_size,
                                   client._seed(round_index, "meta"), alpha, beta)
                out.append(Reply(vehicle=client.vehicle, params=theta, num_examples=client.num_examples,
                                 metrics={"loss_at_global": float(at_global)}))
            return out

        return each_or_alone(clients, work), states
