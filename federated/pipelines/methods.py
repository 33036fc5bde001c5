"""The one train loop over methods, for every kind of experiment and every registered family and strategy.

Every method ``make train`` trains (``TrainSetup.trained_methods``) is a family × sharing ×
personalization (:mod:`federated.registry`); :class:`Trainer` trains each from its spec alone:

- ``local``: every vehicle's learner on its own data, the federation's schedule (S blocks of U
  steps: a one-vehicle federation reproduces it), the vehicles batched;
- ``pooled``: the family's pooled baseline (one model on every vehicle's raw data);
- a strategy: Algorithm 1 on the configured runner (in-process or Flower); the method's model
  of a vehicle is θ̂_S conditioned on its own data, or, with a personalization, the vehicle's
  personalized parameters (on the Flower nodes when the run was there).

What methods share is built once: the clients of a family with the same options (the GP's
``local``, ``pooled``, ``federated`` and ``personalized`` read one set), the federation run of
one family, strategy and options (``federated`` and ``personalized`` read one run). A family
with a training of its own (``fit_method``: the law per headway setting) is handed the
trainer and the models trained before it. A simulated and a recorded experiment differ only
in the calibrated laws the caller passes (each car's, which the families of a recorded
experiment build on).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from federated import registry
from federated.config import TrainSetup
from federated.data import ExperimentData
from federated.federation.builders import make_clients, make_personalization, vehicle_arrays
from federated.federation.client import VehicleClient, train_local_many
from federated.federation.runners import run_federation
from federated.pipelines import tuning


@dataclass
class TrainOutcome:
    """Trained models ``{method: {vehicle: model}}``, θ̂ and round histories of federated methods, and the
    records families and personalizations keep of their choices (``records``: metrics.json key → record)."""

    models: dict[str, dict] = field(default_factory=dict)
    global_params: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    histories: dict[str, list[dict]] = field(default_factory=dict)
    num_examples: dict[str, int] = field(default_factory=dict)
    records: dict[str, dict] = field(default_factory=dict)


def method_models(setup: TrainSetup, spec: registry.MethodSpec, clients: Sequence[VehicleClient], result,
                  records: dict | None = None) -> dict[str, object]:
    """{vehicle: model} of a federated method from its federation's ``result``: θ̂ conditioned on each vehicle's
    data, or the method's personalization of it (a vehicle the Flower run personalized on its node, in
    ``result.personalized``, is conditioned on those parameters). ``records``: where a personalization's
    record of its choice goes (under the family's ``record_key``)."""
    if spec.personalization == registry.NONE:
        return {c.vehicle: c.conditioned(result.params) for c in clients}
    personalization = make_personalization(setup, spec)
    instructions, record = personalization.configure(clients, result.params)
    if record is not None and records is not None:
        records[clients[0].family.record_key or spec.family] = record
    done = (getattr(result, "personalized", None) or {}) if getattr(result, "personal_method", "") == spec.name else {}
    rest = [c for c in clients if c.vehicle not in done]
    ran = dict(zip([c.vehicle for c in rest],
                   personalization.personalize(rest, result.params, instructions, getattr(result, "states", {}))
                   if rest else []))
    return {c.vehicle: personalization.model_from(c, done[c.vehicle]) if c.vehicle in done else ran[c.vehicle]
            for c in clients}


class Trainer:
    """Trains the methods of one experiment (see the module docstring).

    ``laws``: each car's calibrated law (a recorded experiment; the families building on it take it);
    ``arrays``: every vehicle's standardised (z, t), computed once.
    """

    def __init__(self, setup: TrainSetup, data: ExperimentData, laws: dict | None = None):
        self.setup = setup
        self.data = data
        self.laws = laws or {}
        self.arrays = {v: vehicle_arrays(setup.features, vd) for v, vd in data.vehicles.items()}
        self._clients: dict[tuple, list[VehicleClient]] = {}
        self._runs: dict[tuple, object] = {}

    def clients(self, spec: registry.MethodSpec) -> list[VehicleClient]:
        """The method's clients, one per vehicle (shared by the methods of one family and family options)."""
        cls = registry.family(spec.family)
        key = (spec.family, registry.options_of(cls, spec))
        if key not in self._clients:
            self._clients[key] = make_clients(self.setup, spec, self.data.vehicles, self.data.step_length, self.laws,
                                              self.arrays)
        return self._clients[key]

    def personalizing(self, spec: registry.MethodSpec) -> str | None:
        """The one trained method that personalizes ``spec``'s federation (what Flower nodes run after the rounds)."""
        names = [m for m in self.setup.trained_methods
                 if self.setup.method(m).federation == spec.federation
                 and self.setup.method(m).personalization != registry.NONE]
        return names[0] if len(names) == 1 else None

    def federation(self, spec: registry.MethodSpec, outcome: TrainOutcome | None = None):
        """The federation run ``spec`` reads (run once for every method sharing it); its θ̂ and rounds are recorded
        under the name of the federation's unpersonalized method."""
        key = spec.federation
        if key not in self._runs:
            clients = self.clients(spec)
            base = next((m for m in self.setup.trained_methods if self.setup.method(m).federation == key
                         and self.setup.method(m).personalization == registry.NONE), spec.name)
            result = run_federation(self.setup.fed.runner, clients, clients[0].model, self.setup.fed,
                                    desc=f"{self.setup.experiment.name} {base}", setup=self.setup,
                                    method=base, personalize=self.personalizing(spec), spec=spec)
            self._runs[key] = result
            if outcome is not None:
                outcome.global_params[base] = result.params
                outcome.histories[base] = [r.to_dict() for r in result.history]
        return self._runs[key]

    def train(self, spec: registry.MethodSpec, outcome: TrainOutcome) -> dict | None:
        """{vehicle: model} of one method (None: a family's own training found nothing to train)."""
        family_cls = registry.family(spec.family)
        if hasattr(family_cls, "fit_method"):
            family = family_cls(registry.options_of(family_cls, spec), self.setup)
            return family.fit_method(spec, self, outcome)
        if registry.folds_keys(spec):  # a hyperparameter chosen on training folds first
            spec, record = tuning.choose(self, spec)
            outcome.records.setdefault("tuning", {})[spec.name] = record
        clients = self.clients(spec)
        if spec.sharing == registry.LOCAL:
            return dict(zip([c.vehicle for c in clients], train_local_many(clients, self.setup.fed.rounds)))
        if spec.sharing == registry.POOLED:
            return clients[0].family.pooled(clients)
        return method_models(self.setup, spec, clients, self.federation(spec, outcome), outcome.records)

    def train_on(self, data: ExperimentData, spec: registry.MethodSpec) -> dict | None:
        """{vehicle: model} of ``spec`` trained on other data of the experiment (a training fold's), nothing kept."""
        return Trainer(self.setup, data, self.laws).train(spec, TrainOutcome())

    def run(self, outcome: TrainOutcome, methods: Sequence[str] | None = None) -> TrainOutcome:
        """Every method of ``methods`` (default the setup's trained methods) into ``outcome``: the generic ones
        first, then each family's ``finalize`` over its methods, then the families with a training of their own."""
        names = list(self.setup.trained_methods if methods is None else methods)
        own = [m for m in names if hasattr(registry.family(self.setup.method(m).family), "fit_method")]
        for name in [m for m in names if m not in own]:
            outcome.models[name] = self.train(self.setup.method(name), outcome)
        self.finalize(outcome)
        for name in own:
            models = self.train(self.setup.method(name), outcome)
            if models is not None:
                outcome.models[name] = models
        return outcome

    def finalize(self, outcome: TrainOutcome) -> None:
        """Each family's choices made after its methods trained (``finalize(models, trainer)``), in place."""
        by_family: dict[str, list[str]] = {}
        for name in outcome.models:
            by_family.setdefault(self.setup.method(name).family, []).append(name)
        for family, names in by_family.items():
            cls = registry.family(family)
            if hasattr(cls, "finalize"):
                models = {m: outcome.models[m] for m in names}
                record = cls.finalize(models, self)
                outcome.models.update(models)
                if record:
                    outcome.records.update(record)
