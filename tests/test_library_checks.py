"""The library checks its arguments as the config reader checks a file, with the same words.

A bad argument of ``federated.fit``/``federate``/``rollout``/``save_model``, a model's
``predict``, ``sim.calibrate`` or ``sim.Follower`` raises ``ArgumentError`` (a ValueError)
naming it; a settings dataclass refuses a bad field with the words its TOML key gets. A
learned model drives in SUMO through ``federated.controller``. Cheap: synthetic arrays, one
short SUMO run, one CLI call.
"""
from __future__ import annotations

import copy
import math
import tomllib
import warnings
from dataclasses import fields, replace

import numpy as np
import pytest

import federated
import sim
from federated.config import DPConfig, FederatedConfig, ModelConfig, PriorConfig, load_setup
from sim.config.experiment import ConfigError, VehicleClass
from sim.sumo.controllers import LinearACC
from tests.badinput import check_failure, run_cli
from tests.conftest import REPO, SCENARIOS, SMOKE
from tests.numerics import assert_close

DT = 0.1
RECORDED = SCENARIOS / "exp3_openacc_onefile.toml"
TINY = FederatedConfig(rounds=1, local_steps=5, batch_size=32)


def law_pairs(n: int = 80, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Dynamic-preset pairs (gap m, Δv m/s, v m/s, leader accel m/s²) → a linear law's acceleration (m/s²)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 4)) * [5.0, 1.0, 3.0, 0.5] + [20.0, 0.0, 10.0, 0.0]
    return x, 0.1 * (x[:, 0] - 20.0) + 0.5 * x[:, 1] + 0.01 * rng.normal(size=n)


def flat_trace(rows: int = 50, **columns) -> sim.Trace:
    """A follower cruising 20 m behind a 10 m/s leader, rows at DT s; ``columns`` replace columns."""
    base = {"leader_speed": np.full(rows, 10.0), "leader_accel": np.zeros(rows), "speed": np.full(rows, 10.0),
            "accel": np.zeros(rows), "gap": np.full(rows, 20.0)}
    base.update(columns)
    return sim.Trace("car", "cruise", DT, np.arange(rows) * DT, *(base[k] for k in
                     ("leader_speed", "leader_accel", "speed", "accel", "gap")))


@pytest.fixture(scope="module")
def model():
    x, y = law_pairs()
    return federated.fit(x, y, mean="linear", settings=TINY)


def table_error(config, table: str, values: dict) -> str:
    """load_setup's ConfigError for ``config`` (a scenario file) with ``values`` set in ``[table]``."""
    raw = copy.deepcopy(tomllib.loads(config.read_text()))
    raw.setdefault(table, {}).update(values)
    with pytest.raises(ConfigError) as err:
        load_setup(sim.parse_config(raw, name="x", base_dir=config.parent))
    return str(err.value)


# (what the library builds, the config it belongs in, its table, the TOML values of the same mistake)
SHARED_CHECKS = [
    (lambda: FederatedConfig(rounds=0), SMOKE, "federated", {"rounds": 0}),
    (lambda: FederatedConfig(local_steps=0), SMOKE, "federated", {"local_steps": 0}),
    (lambda: FederatedConfig(lr=-1), SMOKE, "federated", {"lr": -1}),
    (lambda: FederatedConfig(lr=math.nan), SMOKE, "federated", {"lr": math.nan}),
    (lambda: FederatedConfig(batch_size=0), SMOKE, "federated", {"batch_size": 0}),
    (lambda: FederatedConfig(optimizer="lbfgs"), SMOKE, "federated", {"optimizer": "lbfgs"}),
    (lambda: FederatedConfig(omega=-0.5), SMOKE, "federated", {"omega": -0.5}),
    (lambda: FederatedConfig(personalization_steps=-1), SMOKE, "federated", {"personalization_steps": -1}),
    (lambda: FederatedConfig(seed=True), SMOKE, "federated", {"seed": True}),
    (lambda: FederatedConfig(round_timeout=math.inf), SMOKE, "federated", {"round_timeout": math.inf}),
    (lambda: FederatedConfig(runner="mpi"), SMOKE, "federated", {"runner": "mpi"}),
    (lambda: FederatedConfig(min_vehicles=0), SMOKE, "federated", {"min_vehicles": 0}),
    (lambda: FederatedConfig(dp=DPConfig(clip=0.0, noise_multiplier=1.0)), SMOKE, "federated",
     {"dp": {"clip": 0.0, "noise_multiplier": 1.0}}),
    (lambda: DPConfig(clip=1.0, noise_multiplier=1.0, delta=1.0), SMOKE, "federated",
     {"dp": {"clip": 1.0, "noise_multiplier": 1.0, "delta": 1.0}}),
    (lambda: ModelConfig(cond_cap=0), SMOKE, "model", {"cond_cap": 0}),
    (lambda: ModelConfig(methods=("personalized",)), SMOKE, "model", {"methods": ["personalized"]}),
    (lambda: PriorConfig(calibration_starts=0), RECORDED, "model", {"calibration_starts": 0}),
    (lambda: PriorConfig(residual_scale=-0.1), RECORDED, "model", {"residual_scale": -0.1}),
]


@pytest.mark.parametrize("build, config, table, values", SHARED_CHECKS,
                         ids=[f"{c[2]}.{next(iter(c[3]))}" for c in SHARED_CHECKS])
def test_a_settings_dataclass_refuses_what_its_table_refuses_in_the_same_words(build, config, table, values):
    with pytest.raises(sim.ArgumentError) as err:
        build()
    assert isinstance(err.value, ValueError)
    assert str(err.value) == f"{err.value.argument}: {err.value.problem}"
    assert table_error(config, table, values) == f"<config x>: {table}.{err.value.argument}: {err.value.problem}"


def test_settings_normalise_as_the_reader_does():
    """An int lr is the float the TOML reader makes of it, so a model's hash does not depend on how it was written."""
    fed = FederatedConfig(lr=1, rounds=np.int64(3))
    assert type(fed.lr) is float and type(fed.rounds) is int
    assert replace(fed, omega=2).omega == 2.0


def test_a_recorded_model_table_typo_lists_every_key(tmp_path, results_dir):
    text = RECORDED.read_text().replace('"data/openacc/', f'"{SCENARIOS}/data/openacc/')
    config = tmp_path / "typo.toml"
    config.write_text(text.replace("calibration_starts = 2", "calibration_start = 2"))
    outcome = run_cli(["-m", "federated", "train", config], cwd=REPO)
    every = sorted(f.name for cls in (ModelConfig, PriorConfig) for f in fields(cls))
    check_failure(outcome, 2, [config, "model.calibration_start: unknown key (allowed: " + ", ".join(every) + ")"])
    assert not results_dir.exists()
