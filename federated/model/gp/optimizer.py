"""The local optimisers of Algorithm 2: Adam and plain SGD over float64 CPU tensors, updated in place.

The same arithmetic as ``torch.optim.Adam`` / ``torch.optim.SGD`` with their defaults on CPU
(the single-tensor path torch takes there), op for op, so every parameter is bit-identical:

    Adam (β₁ = 0.9, β₂ = 0.999, ε = 1e-8), step k = 1, 2, ...:
        m ← lerp(m, g, 1 − β₁),   v ← β₂·v + (1 − β₂)·g²
        θ ← θ − (η / (1 − β₁^k)) · m / (√v / √(1 − β₂^k) + ε)
    SGD:  θ ← θ − η·g

Written here rather than taken from ``torch.optim`` because the first use of any
``torch.optim`` optimiser imports ``torch._dynamo`` (its ``step`` and ``zero_grad`` are
wrapped to disable the compiler): 1.1 CPU-s in every process that trains, which on Flower is
every ClientApp process (one per message on a deployed SuperNode), against a few ms of
arithmetic for a smoke run.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch

BETAS = (0.9, 0.999)
EPS = 1e-8


class SGD:
    """θ ← θ − lr·∇ for every leaf with a gradient (``torch.optim.SGD(leaves, lr)``, no momentum)."""

    def __init__(self, leaves: Sequence[torch.Tensor], lr: float):
        self.leaves, self.lr = list(leaves), float(lr)

    def zero_grad(self) -> None:
        for p in self.leaves:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        for p in self.leaves:
            if p.grad is not None:
                p.add_(p.grad, alpha=-self.lr)


class Adam(SGD):
    """``torch.optim.Adam(leaves, lr)`` with its defaults (module docstring), the moments per leaf."""

    def __init__(self, leaves: Sequence[torch.Tensor], lr: float):
        super().__init__(leaves, lr)
        self.steps = [0] * len(self.leaves)
        self.moments = [(torch.zeros_like(p), torch.zeros_like(p)) for p in self.leaves]

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = BETAS
        for i, p in enumerate(self.leaves):
            if p.grad is None:
                continue
            m, v = self.moments[i]
            self.steps[i] += 1
            k = float(self.steps[i])
            m.lerp_(p.grad, 1 - beta1)
            v.mul_(beta2).addcmul_(p.grad, p.grad, value=1 - beta2)
            step_size = self.lr / (1 - beta1 ** k)
            denom = (v.sqrt() / (1 - beta2 ** k) ** 0.5).add_(EPS)
            p.addcdiv_(m, denom, value=-step_size)


def optimizer(name: str, leaves: Sequence[torch.Tensor], lr: float) -> SGD:
    """The optimiser ``name`` ("adam" or "sgd") over ``leaves``; ValueError for another name."""
    if name == "adam":
        return Adam(leaves, lr)
    if name == "sgd":
        return SGD(leaves, lr)
    raise ValueError(f"unknown optimizer {name!r}")
