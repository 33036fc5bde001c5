"""The one train loop over methods, for every kind of experiment.

Per GP mean family (``zero``: local, pooled, federated, personalized; ``linear``: the same
with ``_mean``), :func:`train_methods` trains the configured methods from the federation's
clients: ``local`` (Algorithm 2 on each vehicle's own data, the vehicles batched),
``pooled`` (one model on every vehicle's data), ``federated`` (Algorithm 1 on the configured
runner; θ̂_S conditioned on each vehicle's own data) and ``personalized`` (Eq. 8 from θ̂_S,
on the Flower nodes when the run was there). A simulated and a recorded experiment differ
only in the two functions the caller passes:

- ``build(mean) -> (template, clients)``: the federation (:func:`plain_clients` for a simulated
  experiment, one GP template; ``recorded.physics_clients`` for recorded cars, each car's GP on
  the residual of its own law);
- ``pool(mean, clients) -> {vehicle: model}``: how the pooled baseline is formed from the
  clients' data (:func:`plain_pool`; ``recorded.residual_pool``).

The privacy sweep retrains the federated and personalized methods through the same ``build``
and :func:`federation_models`.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from federated.config import METHOD_FAMILIES, TrainSetup
from federated.federation.builders import client_settings, make_template
from federated.federation.client import VehicleClient, personalized_models, train_local_many
from federated.federation.runners import run_federation

#: mean -> (template, clients): a federation of one GP mean family
Build = Callable[[str], tuple[object, list[VehicleClient]]]
#: (mean, clients) -> {vehicle: pooled model}
Pool = Callable[[str, list[VehicleClient]], dict]


@dataclass
class TrainOutcome:
    """Trained models ``{method: {vehicle: model}}``, θ̂ and round histories of federated methods."""

    models: dict[str, dict] = field(default_factory=dict)
    global_params: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    histories: dict[str, list[dict]] = field(default_factory=dict)
    num_examples: dict[str, int] = field(default_factory=dict)


def family(methods: Sequence[str], mean: str) -> dict[str, str]:
    """{role (local|pooled|federated|personalized): method name} of ``methods`` in one mean family."""
    return {METHOD_FAMILIES[m][0]: m for m in methods if METHOD_FAMILIES[m][1] == mean}


def federation_models(roles: dict[str, str], clients, result) -> dict[str, dict]:
    """{method: {vehicle: model}} of the federated and personalized roles from a federation result
    (a Flower result carries the nodes' own personalizations)."""
    out = {}
    if "federated" in roles:
        out[roles["federated"]] = {c.vehicle: c.conditioned(result.params) for c in clients}
    if "personalized" in roles:
        out[roles["personalized"]] = personalized_models(clients, result.params, getattr(result, "personalized", None))
    return out


def train_methods(setup: TrainSetup, build: Build, pool: Pool, out: TrainOutcome) -> TrainOutcome:
    """Every configured GP method of ``setup`` into ``out`` (see the module docstring)."""
    fed = setup.fed
    for mean in ("zero", "linear"):
        roles = family(setup.model.methods, mean)
        if not roles:
            continue
        template, clients = build(mean)
        if "local" in roles:
            out.models[roles["local"]] = dict(zip([c.vehicle for c in clients], train_local_many(clients, fed.rounds)))
        if "pooled" in roles:
            out.models[roles["pooled"]] = pool(mean, clients)
        if "federated" in roles:
            name = roles["federated"]
            result = run_federation(fed.runner, clients, template, fed, desc=f"{setup.experiment.name} {name}",
                                    setup=setup, mean=mean)
            out.global_params[name] = result.params
            out.histories[name] = [r.to_dict() for r in result.history]
            out.models.update(federation_models(roles, clients, result))
    return out


def plain_clients(setup: TrainSetup, arrays: dict) -> Build:
    """The federation of a simulated experiment: one GP template, a client per vehicle of ``arrays``."""
    settings = client_settings(setup.fed)

    def build(mean: str):
        template = make_template(setup, mean)
        return template, [VehicleClient(v, template, z, t, settings) for v, (z, t) in arrays.items()]
    return build


def plain_pool(setup: TrainSetup) -> Pool:
    """The pooled baseline of a simulated experiment: one GP on every vehicle's data, shared by all."""
    settings = client_settings(setup.fed)

    def pool(mean: str, clients: list[VehicleClient]) -> dict:
        z = np.concatenate([c.z for c in clients])
        t = np.concatenate([c.t for c in clients])
        pooled = VehicleClient("pooled", clients[0].model, z, t, settings).train_local(setup.fed.rounds)
        return {c.vehicle: pooled for c in clients}
    return pool
