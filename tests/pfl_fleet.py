"""A tiny fleet for the personalized-FL baselines' unit tests (tests/test_pfl_*.py): GP clients on synthetic
standardised data in two groups that differ in their target function, so clustering and personal models matter."""
from __future__ import annotations

import numpy as np

from federated import registry
from federated.federation.builders import strategy_of
from federated.federation.client import ClientSettings, VehicleClient
from federated.model.features import make_feature_spec
from federated.model.gp.gaussian_process import GPSpec
from federated.model.gp.training import SGDSettings
from federated.model.kinds.gp_driver import GPDriverModel

FEATURES = make_feature_spec("dynamic")
SETTINGS = ClientSettings(local_steps=6, sgd=SGDSettings(lr=0.05, batch_size=16, optimizer="sgd"), seed=4, eval_cap=40)


def fleet(n: int = 4, mean: str = "linear", points: int = 50) -> list[VehicleClient]:
    """``n`` vehicles, the even ones t = 1.5 z₀, the odd ones t = −1.5 z₀ (plus noise)."""
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        z = rng.normal(size=(points, FEATURES.dim))
        sign = 1.0 if i % 2 == 0 else -1.0
        t = sign * 1.5 * z[:, 0] + 0.1 * rng.normal(size=points)
        out.append(VehicleClient(f"v{i}", GPDriverModel(GPSpec(FEATURES.dim, mean, 24), FEATURES), z, t, SETTINGS))
    return out


def theta0(mean: str = "linear") -> dict[str, np.ndarray]:
    return fleet(1, mean)[0].model.get_shared()


def shifted(mean: str = "linear", by: float = 0.3) -> dict[str, np.ndarray]:
    """A θ̂ away from θ₀, so a proximal term matters from the first step on."""
    return {k: v + by for k, v in theta0(mean).items()}


def strategy(method: str, mean: str = "linear", **options):
    """The method's strategy over the tiny fleet's record, ``options`` over its own."""
    spec = registry.with_options(registry.method(method), **options)
    model = fleet(1, mean)[0].model
    return strategy_of(spec, model.get_shared(), model.param_bounds(), 1)


def norm(a, b) -> float:
    return float(np.sqrt(sum(np.sum((np.asarray(a[k]) - np.asarray(b[k])) ** 2) for k in a)))
