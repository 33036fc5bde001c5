"""What every runner builds a federation from: a method's family, its clients, its strategy and personalization.

These sit below the runners (in-process and Flower), so a runner never calls back into the
training pipeline for them, and everything comes from the registry
(:mod:`federated.registry`) by the method's name: no family or strategy is named here.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from federated import registry
from federated.config import FederatedConfig, TrainSetup, load_setup
from federated.data import VehicleData, load_experiment
from federated.federation.client import ClientSettings, VehicleClient
from federated.federation.privacy import DPFedAvg, Mechanism
from federated.model.features import FeatureSpec, stacked_pairs
from federated.model.gp.training import SGDSettings


def vehicle_arrays(features: FeatureSpec, vehicle: VehicleData) -> tuple[np.ndarray, np.ndarray]:
    """Standardised (z, t) of a vehicle's training scenarios, concatenated in name order."""
    x, y = stacked_pairs(features, [vehicle.train[scenario] for scenario in sorted(vehicle.train)])
    return features.standardize_x(x), features.standardize_y(y)


def client_settings(fed: FederatedConfig) -> ClientSettings:
    return ClientSettings(
        local_steps=fed.local_steps,
        sgd=SGDSettings(lr=fed.lr, batch_size=fed.batch_size, optimizer=fed.optimizer),
        personalization_steps=fed.personalization_steps,
        omega=fed.omega,
        seed=fed.seed,
    )


def method_spec(setup: TrainSetup, method: str) -> registry.MethodSpec:
    """The method's spec as the experiment configures it (``[methods.<name>]`` options over the registry's)."""
    return setup.method(method)


def make_family(setup: TrainSetup, spec: registry.MethodSpec):
    """The family instance of a method on ``setup``'s experiment (its options from the method's)."""
    cls = registry.family(spec.family)
    return cls(registry.options_of(cls, spec), setup)


def make_template(setup: TrainSetup, mean: str = "zero"):
    """θ₀ and the parameter layout of the GP every vehicle of a simulated experiment shares (``mean`` zero or linear)."""
    return make_family(setup, registry.with_options(registry.method("federated"), mean=mean)).template("", None, 0.0)


def make_clients(setup: TrainSetup, spec: registry.MethodSpec, vehicles: dict[str, VehicleData], step_length: float,
                 laws: dict | None = None, arrays: dict | None = None) -> list[VehicleClient]:
    """One client per vehicle of ``vehicles`` for method ``spec``: the family's template of each vehicle on its own
    training data (``laws``: each car's calibrated law, when the experiment has them; ``arrays``: the (z, t) already
    computed)."""
    family = make_family(setup, spec)
    settings = client_settings(setup.fed)
    laws = laws or {}
    out = []
    for v, vd in vehicles.items():
        z, t = arrays[v] if arrays is not None else vehicle_arrays(setup.features, vd)
        out.append(VehicleClient(v, family.template(v, vd, step_length, laws.get(v)), z, t, settings, family, vd))
    return out


def calibrate_vehicle(setup: TrainSetup, vehicle: str, data: VehicleData, step_length: float):
    """A car's Eq. 1-2 law fitted on its own training segments only (``[model]`` calibration settings): the
    local fit of the family of the experiment's prior method (``[model] prior``)."""
    return make_family(setup, setup.method(setup.prior_method)).template(vehicle, data, step_length)


def strategy_of(spec: registry.MethodSpec, params, bounds, min_replies: int, mechanism: Mechanism | None = None):
    """The strategy of method ``spec`` (its sharing's registered class, its options) over a shared record of
    ``params``' names and shapes and ``bounds``; ``mechanism``: its rounds made private (:class:`DPFedAvg`)."""
    cls = registry.strategy(spec.sharing)
    strategy = cls(params, bounds, min_replies=min_replies, options=registry.options_of(cls, spec))
    if mechanism is None:
        return strategy
    return DPFedAvg(params, bounds, mechanism, min_replies=min_replies, inner=strategy)


def make_strategy(template, fed: FederatedConfig, fleet_size: int | None = None,
                  spec: registry.MethodSpec | None = None):
    """The method's strategy over ``template``'s shared record (default ``federated``'s, FedAvg); with
    ``[federated] dp`` its rounds made private (:class:`DPFedAvg` over a fleet of ``fleet_size``: the n of 1/n)."""
    spec = spec if spec is not None else registry.method("federated")
    mechanism = None
    if fed.dp is not None:
        if fleet_size is None:
            raise ValueError("a private federation needs fleet_size (the 1/n of its aggregation, fixed in advance)")
        mechanism = Mechanism(fed.dp.clip, fed.dp.noise_multiplier, fleet_size,
                              fed.seed if fed.dp.noise_seed is None else fed.dp.noise_seed)
    return strategy_of(spec, template.get_shared(), template.param_bounds(), fed.min_replies, mechanism)


def make_personalization(setup: TrainSetup, spec: registry.MethodSpec):
    """The method's personalization (None for ``none``)."""
    if spec.personalization == registry.NONE:
        return None
    cls = registry.personalization(spec.personalization)
    return cls(registry.options_of(cls, spec), setup.fed)


def make_client(config_path: Path, vehicle: str, method: str = "federated", results_root: Path | None = None,
                setup: TrainSetup | None = None) -> VehicleClient:
    """One vehicle's client of ``method`` from its config, reading only that vehicle's datasets (a node's view).

    ``results_root``: where the node keeps ``<experiment>/data`` (default :func:`sim.datasets.recorder.results_dir`).
    Where the experiment has a calibrated prior, the node first fits its car's law on its own training files
    (:func:`calibrate_vehicle`, as the coordinator does in-process) and the family builds on it; the law
    never leaves the car. ``setup``: the config already parsed (a process hosting many nodes parses it once,
    :mod:`federated.federation.flower.client_app`).
    """
    setup = setup if setup is not None else load_setup(config_path)
    data_dir = setup.data_dir if results_root is None else Path(results_root) / setup.experiment.name / "data"
    data = load_experiment(data_dir, setup.experiment.name, vehicles={vehicle})
    own = data.vehicles[vehicle]
    law = calibrate_vehicle(setup, vehicle, own, data.step_length) if setup.calibrated_prior else None
    return make_clients(setup, setup.method(method), {vehicle: own}, data.step_length,
                        {vehicle: law} if law is not None else None)[0]
