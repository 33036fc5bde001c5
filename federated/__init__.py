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
- files: ``save_model(model, path, about=None)``, ``load_model(path, expect=None)``.

The CLI (``python -m federated train|replay|flower``) and the internal contracts are in
docs/ARCHITECTURE.md.
"""
from __future__ import annotations

_PUBLIC = {
    "api": ("training_arrays", "feature_spec", "fit", "federate", "Federation", "rollout", "speed_rmse"),
    "config": ("FederatedConfig", "load_setup"),
    "features": ("FeatureSpec", "make_feature_spec"),
    "driver_model": ("GPDriverModel", "save_model", "load_model", "ModelFileError"),
    "rollout": ("RolloutResult",),
}
__all__ = [name for names in _PUBLIC.values() for name in names]


def __getattr__(name: str):
    """A public name of :data:`_PUBLIC`, imported from its module on first use."""
    module = next((m for m, names in _PUBLIC.items() if name in names), None)
    if module == "api":
        from federated import api as source
    elif module == "config":
        from federated import config as source
    elif module == "features":
        from federated.model import features as source
    elif module == "driver_model":
        from federated.model import driver_model as source
    elif module == "rollout":
        from federated.model import rollout as source
    else:
        raise AttributeError(f"module 'federated' has no attribute {name!r}")
    value = getattr(source, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
