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
``<exp>/report.md``. Everything is computed before anything is written; then the
outputs are staged together and swapped in with one rename (:mod:`federated.outputs`),
so a failure or a kill at any instant leaves the previous outputs. Data made from another
version of the config's simulation part are refused (:func:`federated.data.check_fresh`).
"""
from __future__ import annotations

import logging
import shutil
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import torch

from sim.base.atomic import WriteError, check_folder, write_atomic
from sim.base.cli import run_each
from sim.config.experiment import ConfigError
from sim.datasets.recorder import largest_first

from federated.config import TrainSetup, check_fleet, load_setup
from federated.data import DataError, ExperimentData, check_fresh, load_experiment
from federated.federation.strategy import FederationError
from federated.model.driver_model import save_model
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.evaluation.scoring import predicted_speeds, rmse
from federated.model.evaluation.uncertainty import score_models
from federated.outputs import FOLDER as OUTPUTS_FOLDER, check_writable, staged_outputs
from federated.pipelines import recorded
from federated.pipelines.methods import TrainOutcome, Trainer
from federated.pipelines.privacy_sweep import privacy_record, test_rmse
from federated.records import record_text, rounded
from federated.report import figures, uncertainty_figures
from federated.report.fleet_figures import FIGURE as CURVES_FIGURE, learning_curve_figure
from federated.report.replay_figures import FIGURE_DIR as REPLAY_FIGURES
from federated.report.document import write_report
from federated.report.roles import ReportMethods

log = logging.getLogger("federated.pipelines.train")


def train_experiment(setup: TrainSetup, data: ExperimentData) -> tuple[TrainOutcome, Trainer]:
    """Train every configured method (see the module table): the one train loop of
    :mod:`federated.pipelines.methods`; returns the outcome and the trainer (its clients serve the privacy sweep)."""
    trainer = Trainer(setup, data)
    out = TrainOutcome(num_examples={v: int(len(t)) for v, (_, t) in trainer.arrays.items()})
    return trainer.run(out), trainer


def evaluate(outcome: TrainOutcome, data: ExperimentData) -> tuple[dict, dict]:
    """RMSE ``{method: {vehicle: {scenario: m/s}}}`` and the predicted speed traces."""
    scores: dict = {}
    traces: dict = {}
    pairs = [(method, vehicle, scenario, model, traj) for method, models in outcome.models.items()
             for vehicle, model in models.items() for scenario, traj in sorted(data.vehicles[vehicle].test.items())]
    preds = predicted_speeds([(model, traj) for *_, model, traj in pairs])  # every rollout stepped together
    for (method, vehicle, scenario, _, traj), pred in zip(pairs, preds):
        scores.setdefault(method, {}).setdefault(vehicle, {})[scenario] = rmse(pred, traj.speed)
        traces.setdefault(method, {}).setdefault(vehicle, {})[scenario] = pred
    return scores, traces


def metrics_record(setup: TrainSetup, data: ExperimentData, outcome: TrainOutcome, scores: dict,
                   privacy: dict | None = None) -> dict:
    """The content of metrics.json (no paths, no timings: byte-identical for a seed)."""
    return rounded({
        **({"privacy": privacy} if privacy is not None else {}),
        "experiment": setup.experiment.name,
        "rmse": scores,
        "settings": {
            "model": {**asdict(setup.model), "inputs": list(setup.features.inputs)},
            "federated": {k: v for k, v in asdict(setup.fed).items() if v is not None},  # dp: only when on
            "features": setup.features.to_dict(),
            "averaged": "log sigma_o, log lengthscale (per input), log sigma_eps; mean_weights (linear mean) as is",
            "step_length": data.step_length,
            "vehicles": {v: {"class": vd.class_name, "train": sorted(vd.train), "test": sorted(vd.test)}
                         for v, vd in data.vehicles.items()},
            **({"report": asdict(setup.report)} if setup.report.paper_claims is not None else {}),
            # [methods] / [plugins]: each trained method's spec, so that the report reads its roles without the
            # user's modules (otherwise the registry's built-in table is the experiment's, and nothing is added)
            **({"methods": {m: setup.method(m).record() for m in setup.trained_methods}}
               if setup.methods_configured else {}),
        },
        "num_examples": outcome.num_examples,
        "global_params": outcome.global_params,
        "rounds": outcome.histories,
        "data": {**{k: data.manifest.get(k) for k in ("config_hash", "seed", "sumo_version", "sim_hash")},
                 **({"source": "network"} if "network" in data.manifest else {})},  # AVs logged in a SUMO network
        "model_hash": setup.model_hash,
        **({"fleet": fleet_record(setup)} if setup.experiment.fleet is not None else {}),
    })


def fleet_record(setup: TrainSetup) -> dict:
    """metrics.json ``fleet`` (a [fleet] config only): its families and every vehicle's family."""
    info = setup.experiment.fleet.as_dict()
    return {"families": info["families"], "vehicle_family": info["vehicle_family"]}


def model_about(setup: TrainSetup, method: str, vehicle: str) -> dict:
    """What a model file records it belongs to (``federated.model.driver_model.ABOUT_KEYS``)."""
    return {"experiment": setup.experiment.name, "vehicle": vehicle, "method": method,
            "preset": setup.model.preset, "sim_hash": setup.experiment.sim_hash, "model_hash": setup.model_hash}


def write_outputs(setup: TrainSetup, stage: Path, models: dict[str, dict[str, GPDriverModel]],
                  pngs: dict[str, bytes], metrics_text: str) -> None:
    """Into the staging folder: models/ (new), figures/*.png, metrics.json, report.md.

    The replay (replay.json, figures/replay/) is kept only when the new metrics.json is
    byte-identical to the one it was replayed from (a seeded rerun: the same models);
    otherwise it describes models that no longer exist and is removed, so report.md never
    shows a closed loop of other models (rerun ``make replay``).
    """
    old_metrics = stage / "metrics.json"
    if not (old_metrics.is_file() and old_metrics.read_text(encoding="utf-8") == metrics_text):
        (stage / "replay.json").unlink(missing_ok=True)
        shutil.rmtree(stage / "figures" / REPLAY_FIGURES, ignore_errors=True)
    shutil.rmtree(stage / "models", ignore_errors=True)
    for method, per_vehicle in models.items():
        for vehicle, model in per_vehicle.items():
            save_model(model, stage / "models" / method / f"{vehicle}.pt", model_about(setup, method, vehicle))
    shutil.rmtree(stage / "figures" / "recorded", ignore_errors=True)  # a [recorded] experiment's figures
    for old in (stage / "figures").glob("*.png"):
        old.unlink()
    for name, png in pngs.items():
        write_atomic(stage / "figures" / name, png)
    write_atomic(stage / "metrics.json", metrics_text)
    write_report(stage)


def train_one(config_path: Path, runner: str | None = None) -> tuple[Path, bool]:
    """Train, score and report one experiment; returns its results folder and whether anything
    was scored (``test = []``: models trained, nothing scored)."""
    setup = load_setup(config_path, runner)
    check_folder(setup.out_dir / OUTPUTS_FOLDER)  # a file where the results folder should be: exit 1, not "no data"
    data = load_experiment(setup.data_dir, setup.experiment.name)
    check_fresh(data, setup.experiment, setup.data_dir)
    if setup.experiment.segment_data:  # its cars are known from its datasets: checked before any work
        check_fleet(setup.experiment.path, setup.fed, len(data.vehicles), " in its datasets")
    out = setup.out_dir
    check_writable(out)  # before minutes of training
    if setup.prior is not None:  # a [recorded] experiment: calibrated baseline + rollout scores
        outcome = recorded.train_recorded(setup, data)
        record = metrics_record(setup, data, outcome, outcome.rmse, outcome.privacy)
        record["settings"]["prior"] = outcome.prior_settings
        metrics_text = record_text({**record, **outcome.record})
        pngs = outcome.figures
    else:
        outcome, trainer = train_experiment(setup, data)
        scores, traces = evaluate(outcome, data)
        privacy = privacy_record(setup, len(data.vehicles), trainer, test_rmse(data) if data.has_test else None)
        record = metrics_record(setup, data, outcome, scores, privacy)
        uncertainty, bands = score_models(outcome.models, data, setup.fed.seed)  # NLPD, coverage, rollout bands
        record = {**record, **rounded(outcome.records), "uncertainty": rounded(uncertainty)}
        metrics_text = record_text(record)
        pngs = figures.render_all(setup, data, traces)  # {file name: png bytes}, before any write
        pngs.update(uncertainty_figures.render_all(data, record["uncertainty"], bands, setup.features.dynamic,
                                                   ReportMethods.of_setup(setup)))
        if (curves_png := learning_curve_figure(record)) is not None:  # a fleet: rmse vs minutes of data
            pngs[CURVES_FIGURE] = curves_png
    with staged_outputs(out) as stage:
        write_outputs(setup, stage, outcome.models, pngs, metrics_text)
    return out, data.has_test


def train_main(configs: Sequence[Path], runner: str | None = None, jobs: int = 1) -> int:
    """CLI entry (``python -m federated train``): 0 on success, 2 on bad input, 1 on failure;
    ``jobs > 1``: the experiments on that many processes, largest datasets first, and those on Flower
    one at a time after them (:func:`sim.base.cli.run_each`)."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)  # b ≤ 256 Cholesky steps: one thread is fastest and deterministic
    paths = [Path(p) for p in configs]
    return run_each(largest_first(paths) if jobs > 1 else paths, lambda path: train_status(path, runner), jobs, "train",
                    alone=lambda path: on_flower(path, runner))


def on_flower(path: Path, runner: str | None = None) -> bool:
    """Whether ``path`` trains on Flower (``runner``, else its ``[federated].runner``): such a run starts
    a federation of processes and does not share the machine with other trainings. A config that
    does not parse is not (its training reports why)."""
    if runner is not None:
        return runner == "flower"
    try:
        return load_setup(path).fed.runner == "flower"
    except (ConfigError, DataError, OSError):
        return False


def train_status(path: Path, runner: str | None = None) -> tuple[int, str]:
    """:func:`train_one` as (exit status, the line to print): what the CLI runs per config."""
    try:
        out, scored = train_one(path, runner)
    except (ConfigError, DataError) as exc:
        return 2, str(exc)
    except (FederationError, FloatingPointError) as exc:
        return 1, f"{path}: training failed: {exc}"
    except WriteError as exc:
        return 1, f"{exc} (previous results of {path.stem!r} left as they were)"
    wrote = f"wrote {out}/metrics.json, report.md, figures/, models/"
    if scored:
        return 0, f"{path.stem}: {wrote}"
    return 0, f"{path.stem}: no test scenarios: models trained, nothing scored ({wrote})"
