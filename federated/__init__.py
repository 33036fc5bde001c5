"""Federated GP driver models: fit, federate, personalize, roll out (the paper's Alg. 1-2, Eq. 8).

Library API (docs/library.md; loaded on first use, so ``import federated`` imports no torch):

- arrays: ``training_arrays(trajectories, features="dynamic") -> (x, y)``, ``feature_spec``,
  ``make_feature_spec``, ``FeatureSpec``;
- models: ``fit(x, y, features, mean=, settings=, cond_cap=) -> GPDriverModel`` (one vehicle,
  Algorithm 2), ``federate({vehicle: (x, y)}, features, ...) -> Federation`` (Algorithm 1
  in-process, then each vehicle's federated and personalized model), ``FederatedConfig``
  (the settings: rounds, local_steps, lr, batch_size, omega, dp, ...), ``load_setup(config)``
  (a config's settings and feature spec); a model's ``predict(x)`` and
  ``predict_dist(x) -> (mean, variance)``;
- evaluation: ``rollout(model, trajectory) -> RolloutResult`` (open loop along the leader),
  ``speed_rmse(model, trajectory)``;
- in SUMO: ``controller(model)``, the model as a ``sim`` controller (``sim.Follower(name,
  federated.controller(model), initial_gap=...)``);
- files: ``save_model(model, path, about=None)``, ``load_model(path, expect=None)``;
- errors: ``ArgumentError`` (a ValueError naming the bad argument, in the words of the config
  key it matches), ``ModelFileError``.

The CLI (``python -m federated train|replay|flower``) and the internal contracts are in
docs/ARCHITECTURE.md.
"""
from __future__ import annotations

import importlib

_PUBLIC = {  # module → its public names
    "federated.api": ("training_arrays", "feature_spec", "fit", "federate", "Federation", "rollout", "speed_rmse",
                      "controller"),
    "federated.config": ("FederatedConfig", "DPConfig", "load_setup"),
    "federated.model.features": ("FeatureSpec", "make_feature_spec"),
    "federated.model.kinds.gp_driver": ("GPDriverModel",),
    "federated.model.driver_model": ("DriverModel", "save_model", "load_model", "ModelFileError"),
    "federated.model.evaluation.rollout": ("RolloutResult",),
    "sim.config.arguments": ("ArgumentError",),
}
__all__ = [name for names in _PUBLIC.values() for name in names]


def __getattr__(name: str):
    """A public name of :data:`_PUBLIC`, imported from its module on first use."""
    module = next((m for m, names in _PUBLIC.items() if name in names), None)
    if module is None:
        raise AttributeError(f"module 'federated' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
