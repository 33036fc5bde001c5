"""What every runner builds a federation from: the template model, the strategy, a vehicle's client.

These sit below the runners (in-process and Flower), so a runner never calls back into
the training pipeline for them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from federated.config import FederatedConfig, TrainSetup, load_setup
from federated.data import VehicleData, load_experiment
from federated.federation.client import ClientSettings, VehicleClient
from federated.federation.privacy import DPFedAvg, Mechanism
from federated.federation.strategy import FedAvg
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.features import FeatureSpec, stacked_pairs
from federated.model.gp.gaussian_process import GPSpec
from federated.model.kinds.physics_mean import LawMean
from federated.model.kinds.physics_model import PhysicsDriverModel, calibrate_model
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


def make_template(setup: TrainSetup, mean: str) -> GPDriverModel:
    """θ₀ and the parameter layout every vehicle shares (GP prior mean ``zero`` or ``linear``)."""
    return GPDriverModel(GPSpec(setup.features.dim, mean, setup.model.cond_cap), setup.features)


def calibrate_vehicle(setup: TrainSetup, vehicle: str, data: VehicleData, step_length: float) -> PhysicsDriverModel:
    """A car's Eq. 1-2 law fitted on its own training segments only (``[model]`` calibration settings)."""
    prior = setup.prior
    return calibrate_model(vehicle, data.train_trajectories(), step_length,
                           lag=prior.calibration_lag, starts=prior.calibration_starts, seed=setup.experiment.seed)


def physics_template(setup: TrainSetup, mean: str, law: PhysicsDriverModel | None, step_length: float) -> GPDriverModel:
    """A car's GP on the residual of its own law (``law`` None: no law, a plain GP in that class); the
    shared record is the residual GP's, the same layout for every car."""
    return GPDriverModel(GPSpec(setup.features.dim, mean, setup.model.cond_cap), setup.features,
                         law_prior=LawMean(setup.features, None if law is None else law.vehicle_class, step_length))


def make_strategy(template: GPDriverModel, fed: FederatedConfig, fleet_size: int | None = None) -> FedAvg:
    """FedAvg, or with ``[federated] dp`` the private :class:`DPFedAvg` over a fleet of ``fleet_size`` (n of 1/n)."""
    if fed.dp is None:
        return FedAvg(template.get_shared(), template.param_bounds(), min_replies=fed.min_replies)
    if fleet_size is None:
        raise ValueError("a private federation needs fleet_size (the 1/n of its aggregation, fixed in advance)")
    mechanism = Mechanism(fed.dp.clip, fed.dp.noise_multiplier, fleet_size,
                          fed.seed if fed.dp.noise_seed is None else fed.dp.noise_seed)
    return DPFedAvg(template.get_shared(), template.param_bounds(), mechanism, min_replies=fed.min_replies)


def make_client(config_path: Path, vehicle: str, mean: str = "zero", results_root: Path | None = None,
                setup: TrainSetup | None = None) -> VehicleClient:
    """One vehicle's client from its config, reading only that vehicle's datasets (a node's view).

    ``results_root``: where the node keeps ``<experiment>/data`` (default :func:`sim.datasets.recorder.results_dir`).
    A ``[recorded]`` experiment: the node first fits its car's law on its own training files
    (:func:`calibrate_vehicle`, as the coordinator does in-process; ``prior = "none"``: no law), and
    the client trains the GP on that law's residual; the law never leaves the car. ``setup``: the
    config already parsed (a process hosting many nodes parses it once, :mod:`federated.federation.flower.client_app`).
    """
    setup = setup if setup is not None else load_setup(config_path)
    data_dir = setup.data_dir if results_root is None else Path(results_root) / setup.experiment.name / "data"
    data = load_experiment(data_dir, setup.experiment.name, vehicles={vehicle})
    own = data.vehicles[vehicle]
    z, t = vehicle_arrays(setup.features, own)
    if setup.prior is not None:  # a [recorded] experiment: the model class its pipeline trains
        law = calibrate_vehicle(setup, vehicle, own, data.step_length) if setup.prior.prior == "calibrated" else None
        return VehicleClient(vehicle, physics_template(setup, mean, law, data.step_length), z, t,
                             client_settings(setup.fed))
    return VehicleClient(vehicle, make_template(setup, mean), z, t, client_settings(setup.fed))
