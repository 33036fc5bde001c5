"""What a fold study reads: a trained experiment named by its one CLI argument, and its calibrated laws.

:func:`study_main` is the ``main`` of ``studies.variance_folds``, ``studies.setting_effect`` and
``studies.response_delay``: ``python -m studies.<name> CONFIG`` loads the config and its datasets and
runs the study on them (:func:`fold_medians` its summary per candidate); bad input is one ``error:`` line (exit 2: a config, dataset or model file
that is missing or stale), SIGINT/SIGTERM as every drivefed command (:func:`sim.base.cli.run_main`).
"""
from __future__ import annotations

import json
import statistics
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from sim.base.atomic import write_atomic
from sim.base.cli import fail, run_main
from sim.config.experiment import ConfigError

from federated.config import TrainSetup, load_setup
from federated.data import DataError, ExperimentData, load_experiment
from federated.model.driver_model import ModelFileError, load_model
from federated.model.kinds.physics_model import PhysicsDriverModel


def calibrated_laws(setup: TrainSetup, cars: Sequence[str]) -> dict[str, PhysicsDriverModel]:
    """car → its ``calibrated`` law from ``results/<exp>/models`` (checked against the config's model_hash)."""
    folder = setup.out_dir / "models" / "calibrated"
    return {car: load_model(folder / f"{car}.pt", {"method": "calibrated", "model_hash": setup.model_hash})
            for car in sorted(cars)}


def fold_medians(folds: Mapping[str, dict]) -> dict:
    """{"folds": n, "speed_rmse", "gap_rmse"}: the medians over a study's folds (fold → window scores; None
    for no fold)."""
    if not folds:
        return {"folds": 0, "speed_rmse": None, "gap_rmse": None}
    return {"folds": len(folds), **{q: statistics.median(f[q] for f in folds.values()) for q in ("speed_rmse", "gap_rmse")}}


def report(setup: TrainSetup, name: str, result: dict, table: str) -> None:
    """Print a study's ``table`` and write its ``result`` as ``results/<exp>/<name>.json``."""
    print(table)
    write_atomic(setup.out_dir / f"{name}.json", json.dumps(result, indent=1, sort_keys=True) + "\n")


def study_main(name: str, study: Callable[[TrainSetup, ExperimentData], None], argv: list[str] | None = None) -> int:
    """``python -m studies.<name> CONFIG``: ``study(setup, data)`` on the trained experiment (module docstring)."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print(f"usage: python -m studies.{name} CONFIG", file=sys.stderr)
        return 2

    def body() -> int:
        try:
            setup = load_setup(Path(args[0]))
            study(setup, load_experiment(setup.data_dir, setup.experiment.name))
        except (ConfigError, DataError, ModelFileError) as exc:
            return fail(str(exc), 2)
        return 0

    return run_main(body)
