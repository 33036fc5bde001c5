"""``make train``: every method on every vehicle of an experiment, scored and reported.

Methods (``[model].methods``; the ``_mean`` family uses the GP's shared linear mean):

| method | what | prediction conditions on |
| --- | --- | --- |
| ``local``/``local_mean`` | Alg. 2 on the vehicle's own data, S blocks of U steps | own data |
| ``pooled``/``pooled_mean`` | one model, Alg. 2 on every vehicle's raw data (the baseline the paper argues against), S blocks of U steps | pooled data |
| ``federated``/``federated_mean`` | Alg. 1: S rounds × U local steps, FedAvg; θ̂_S | own data |
| ``personalized``/``personalized_mean`` | Eq. 8 from θ̂_S on own data | own data |

Every method takes S·U minibatch steps of size b from θ₀ (personalization adds its own
steps), so the comparisons differ by sharing, not by budget. ``federated`` and
``personalized`` are the paper's literal method (zero-mean GP, θ = (σ_o, l, σ_ε) shared).

Outputs, per experiment, under ``$DRIVEFED_RESULTS`` (default ``results/``):
``<exp>/metrics.json``, ``<exp>/models/<method>/<vehicle>.pt``, ``<exp>/figures/*.png``,
``<exp>/report.md``. Everything is computed before anything is written; every file is
written atomically and the models folder is swapped in whole.
"""
from __future__ import annotations

import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from sim.atomic import replace_folder, write_atomic
from sim.config import ConfigError, ExperimentConfig, load_config
from sim.recorder import results_dir

from federated.client import ClientSettings, VehicleClient
from federated.config import METHOD_FAMILIES, FederatedConfig, ModelConfig, parse_federated, parse_model
from federated.data import DataError, ExperimentData, VehicleData, load_experiment
from federated.evaluate import predicted_speed, rmse
from federated.features import FeatureSpec, make_feature_spec, training_pairs
from federated.gp import GPSpec
from federated.models import GPDriverModel, save_model
from federated.runner import FederationResult, run_inprocess
from federated.strategy import FedAvg, FederationError
from federated.training import SGDSettings

log = logging.getLogger("federated.pipeline")


@dataclass(frozen=True)
class TrainSetup:
    """A parsed experiment with its model and federated settings."""

    experiment: ExperimentConfig
    model: ModelConfig
    fed: FederatedConfig
    features: FeatureSpec

    @property
    def data_dir(self) -> Path:
        return results_dir() / self.experiment.name / "data"

    @property
    def out_dir(self) -> Path:
        return results_dir() / self.experiment.name


def load_setup(config_path: Path, runner: str | None = None) -> TrainSetup:
    """Parse a config; ``runner`` (inprocess|flower) overrides ``[federated].runner``."""
    exp = load_config(config_path)
    model = parse_model(exp.extra.get("model"), exp.path)
    fed = parse_federated(exp.extra.get("federated"), exp.path, exp.seed)
    if runner is not None:
        if runner not in ("inprocess", "flower"):
            raise ConfigError(f"--runner must be inprocess or flower, got {runner!r}")
        fed = FederatedConfig(**{**asdict(fed), "runner": runner})
    return TrainSetup(exp, model, fed, make_feature_spec(model.preset, model.inputs))


def vehicle_arrays(features: FeatureSpec, vehicle: VehicleData) -> tuple[np.ndarray, np.ndarray]:
    """Standardised (z, t) of a vehicle's training scenarios, concatenated in name order."""
    xs, ys = [], []
    for scenario in sorted(vehicle.train):
        traj = vehicle.train[scenario]
        x, y = training_pairs(features, traj, traj.step_length)
        xs.append(x)
        ys.append(y)
    return features.standardize_x(np.concatenate(xs)), features.standardize_y(np.concatenate(ys))


def client_settings(fed: FederatedConfig) -> ClientSettings:
    return ClientSettings(
        local_steps=fed.local_steps,
        sgd=SGDSettings(lr=fed.lr, batch_size=fed.batch_size, optimizer=fed.optimizer),
        personalization_steps=fed.personalization_steps,
        omega=fed.omega,
        seed=fed.seed,
    )


def make_template(setup: TrainSetup, mean: str) -> GPDriverModel:
    return GPDriverModel(GPSpec(setup.features.dim, mean, setup.model.cond_cap), setup.features)


def make_client(config_path: Path, vehicle: str, mean: str = "zero", results_root: Path | None = None) -> VehicleClient:
    """One vehicle's client from its config, reading only that vehicle's datasets (a node's view).

    ``results_root``: where the node keeps ``<experiment>/data`` (default :func:`results_dir`).
    """
    setup = load_setup(config_path)
    data_dir = setup.data_dir if results_root is None else Path(results_root) / setup.experiment.name / "data"
    data = load_experiment(data_dir, setup.experiment.name, vehicles={vehicle})
    z, t = vehicle_arrays(setup.features, data.vehicles[vehicle])
    return VehicleClient(vehicle, make_template(setup, mean), z, t, client_settings(setup.fed))


def make_strategy(template: GPDriverModel, fed: FederatedConfig) -> FedAvg:
    return FedAvg(template.get_shared(), template.param_bounds(), min_replies=fed.min_replies)


def run_federation(
    runner: str, clients: Sequence[VehicleClient], template: GPDriverModel, fed: FederatedConfig, desc: str,
    setup: TrainSetup | None = None, mean: str = "zero",
) -> FederationResult:
    """Algorithm 1 on the chosen runner; both take the same clients and strategy.

    ``flower`` calls ``federated.flower_app.run_flower(clients, initial_params, strategy,
    rounds, round_timeout=, progress=, desc=, setup=, mean=)`` (same result type).
    """
    strategy = make_strategy(template, fed)
    timeout = fed.round_timeout or None
    if runner == "inprocess":
        return run_inprocess(clients, template.get_shared(), strategy, fed.rounds, round_timeout=timeout, desc=desc)
    try:
        from federated.flower_app import run_flower
    except ImportError as exc:
        raise ConfigError(f"runner 'flower' is unavailable ({exc}); install the extra: pip install -e '.[flower]'") from None
    return run_flower(clients, template.get_shared(), strategy, fed.rounds, round_timeout=timeout, progress=True,
                      desc=desc, setup=setup, mean=mean)


@dataclass
class TrainOutcome:
    """Trained models ``{method: {vehicle: model}}``, θ̂ and round histories of federated methods."""

    models: dict[str, dict[str, GPDriverModel]] = field(default_factory=dict)
    global_params: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    histories: dict[str, list[dict]] = field(default_factory=dict)
    num_examples: dict[str, int] = field(default_factory=dict)


def train_experiment(setup: TrainSetup, data: ExperimentData) -> TrainOutcome:
    """Train every configured method (see the module table)."""
    out = TrainOutcome()
    fed = setup.fed
    arrays = {v: vehicle_arrays(setup.features, vd) for v, vd in data.vehicles.items()}
    out.num_examples = {v: int(len(t)) for v, (_, t) in arrays.items()}
    settings = client_settings(fed)
    methods = setup.model.methods
    for mean in ("zero", "linear"):
        family = {METHOD_FAMILIES[m][0]: m for m in methods if METHOD_FAMILIES[m][1] == mean}
        if not family:
            continue
        template = make_template(setup, mean)
        clients = [VehicleClient(v, template, z, t, settings) for v, (z, t) in arrays.items()]
        if "local" in family:
            out.models[family["local"]] = {c.vehicle: c.train_local(fed.rounds) for c in clients}
        if "pooled" in family:
            z = np.concatenate([arrays[v][0] for v in arrays])
            t = np.concatenate([arrays[v][1] for v in arrays])
            pooled = VehicleClient("pooled", template, z, t, settings).train_local(fed.rounds)
            out.models[family["pooled"]] = {v: pooled for v in arrays}
        if "federated" in family:
            name = family["federated"]
            result = run_federation(fed.runner, clients, template, fed, desc=f"{setup.experiment.name} {name}",
                                    setup=setup, mean=mean)
            out.global_params[name] = result.params
            out.histories[name] = [r.to_dict() for r in result.history]
            out.models[name] = {c.vehicle: c.conditioned(result.params) for c in clients}
            if "personalized" in family:
                # On Flower each node personalizes on its own data and returns θ_personal;
                # in-process the vehicle client runs Eq. 8 here. Both give the same θ (tested).
                done = getattr(result, "personalized", None) or {}
                out.models[family["personalized"]] = {
                    c.vehicle: c.conditioned(done[c.vehicle]) if c.vehicle in done else c.personalize(result.params)
                    for c in clients}
    return out


def evaluate(outcome: TrainOutcome, data: ExperimentData) -> tuple[dict, dict]:
    """RMSE ``{method: {vehicle: {scenario: m/s}}}`` and the predicted speed traces."""
    scores: dict = {}
    traces: dict = {}
    for method, models in outcome.models.items():
        for vehicle, model in models.items():
            for scenario, traj in sorted(data.vehicles[vehicle].test.items()):
                pred = predicted_speed(model, traj)
                scores.setdefault(method, {}).setdefault(vehicle, {})[scenario] = rmse(pred, traj.speed)
                traces.setdefault(method, {}).setdefault(vehicle, {})[scenario] = pred
    return scores, traces


def _round(value, digits: int = 6):
    """Floats to ``digits`` significant digits, recursively (stable metrics bytes)."""
    if isinstance(value, dict):
        return {str(k): _round(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_round(v, digits) for v in value]
    if isinstance(value, np.ndarray):
        return _round(value.tolist(), digits)
    if isinstance(value, (float, np.floating)):
        return float(f"{float(value):.{digits}g}")
    if isinstance(value, np.integer):
        return int(value)
    return value


def metrics_record(setup: TrainSetup, data: ExperimentData, outcome: TrainOutcome, scores: dict) -> dict:
    """The content of metrics.json (no paths, no timings: byte-identical for a seed)."""
    return _round({
        "experiment": setup.experiment.name,
        "rmse": scores,
        "settings": {
            "model": {**asdict(setup.model), "inputs": list(setup.features.inputs)},
            "federated": asdict(setup.fed),
            "features": setup.features.to_dict(),
            "averaged": "log sigma_o, log lengthscale (per input), log sigma_eps; mean_weights (linear mean) as is",
            "step_length": data.step_length,
            "vehicles": {v: {"class": vd.class_name, "train": sorted(vd.train), "test": sorted(vd.test)}
                         for v, vd in data.vehicles.items()},
        },
        "num_examples": outcome.num_examples,
        "global_params": outcome.global_params,
        "rounds": outcome.histories,
        "data": {k: data.manifest.get(k) for k in ("config_hash", "seed", "sumo_version")},
    })


def _write_models(out_dir: Path, models: dict[str, dict[str, GPDriverModel]]) -> None:
    """Write every model into a fresh folder, then swap it in for ``models/``."""

    def fill(staging: Path) -> None:
        for method, per_vehicle in models.items():
            for vehicle, model in per_vehicle.items():
                save_model(model, staging / method / f"{vehicle}.pt")

    replace_folder(out_dir / "models", fill)


def train_one(config_path: Path, runner: str | None = None) -> Path:
    """Train, score and report one experiment; returns its results folder."""
    from federated import figures, report

    setup = load_setup(config_path, runner)
    data = load_experiment(setup.data_dir, setup.experiment.name)
    outcome = train_experiment(setup, data)
    scores, traces = evaluate(outcome, data)
    record = metrics_record(setup, data, outcome, scores)
    metrics_text = json.dumps(record, indent=1, sort_keys=True) + "\n"
    pngs = figures.render_all(setup, data, traces)  # {file name: png bytes}, before any write
    out = setup.out_dir
    _write_models(out, outcome.models)
    for name, png in pngs.items():
        write_atomic(out / "figures" / name, png)
    write_atomic(out / "metrics.json", metrics_text)
    report.write_report(out)
    return out


def train_main(configs: Sequence[Path], runner: str | None = None) -> int:
    """CLI entry (``python -m federated train``): 0 on success, 2 on bad input, 1 on failure."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)  # b ≤ 256 Cholesky steps: one thread is fastest and deterministic
    for path in configs:
        try:
            out = train_one(Path(path), runner)
        except (ConfigError, DataError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except (FederationError, FloatingPointError) as exc:
            print(f"error: {path}: training failed: {exc}", file=sys.stderr)
            return 1
        print(f"{Path(path).stem}: wrote {out}/metrics.json, report.md, figures/, models/")
    return 0
