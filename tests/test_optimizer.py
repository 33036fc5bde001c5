"""federated.model.gp.optimizer: Adam and SGD as torch.optim's with their defaults, without torch.optim."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from federated.model.gp.optimizer import optimizer
from tests.numerics import assert_close


def trajectory(make, steps: int = 60, seed: int = 0) -> list[np.ndarray]:
    """The leaves after each of ``steps`` steps on a fixed non-quadratic loss (gradients by autograd)."""
    g = torch.Generator().manual_seed(seed)
    leaves = [torch.randn(3, dtype=torch.float64, generator=g).requires_grad_(),
              torch.randn(2, 4, dtype=torch.float64, generator=g).requires_grad_()]
    opt = make(leaves)
    out = []
    for k in range(steps):
        opt.zero_grad()
        loss = (leaves[0] ** 4).sum() + torch.sin(3 * leaves[1]).sum() * (1 + 0.1 * k) + (leaves[0].sum() - 1) ** 2
        loss.backward()
        opt.step()
        out.append(np.concatenate([p.detach().numpy().ravel().copy() for p in leaves]))
    return out


@pytest.mark.parametrize("name, reference", [("adam", torch.optim.Adam), ("sgd", torch.optim.SGD)])
def test_steps_are_torch_optims(name, reference):
    ours = trajectory(lambda leaves: optimizer(name, leaves, 0.05))
    theirs = trajectory(lambda leaves: reference(leaves, lr=0.05))
    assert not np.allclose(ours[0], ours[-1])  # the parameters moved
    for k, (a, b) in enumerate(zip(ours, theirs)):
        assert_close(a, b, err_msg=f"step {k}")


def test_a_leaf_without_gradient_is_left_alone():
    a, b = torch.ones(2, dtype=torch.float64, requires_grad=True), torch.ones(2, dtype=torch.float64, requires_grad=True)
    opt = optimizer("adam", [a, b], 0.1)
    (a ** 2).sum().backward()
    opt.step()
    assert torch.equal(b.detach(), torch.ones(2, dtype=torch.float64)) and not torch.equal(a.detach(), b.detach())
    with pytest.raises(ValueError, match="unknown optimizer 'lbfgs'"):
        optimizer("lbfgs", [a], 0.1)


def test_training_does_not_import_the_compiler():
    """The reason for the module: torch.optim's first use imports torch._dynamo (~1 CPU-s a process)."""
    code = ("import sys, numpy as np\n"
            "from federated.model.gp.gaussian_process import GPSpec\n"
            "from federated.model.gp.training import SGDSettings, sgd_steps\n"
            "from federated.model.features import make_feature_spec\n"
            "from federated.model.kinds.gp_driver import GPDriverModel\n"
            "fs = make_feature_spec('dynamic', ('gap', 'dv', 'speed'))\n"
            "m = GPDriverModel(GPSpec(3, 'zero', 16), fs)\n"
            "rng = np.random.default_rng(0)\n"
            "sgd_steps(m, rng.normal(size=(40, 3)), rng.normal(size=40), 3, SGDSettings(lr=0.05, batch_size=8), 0)\n"
            "print('torch._dynamo' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "False"
