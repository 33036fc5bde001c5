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


def test_fit_refuses_bad_settings_instead_of_training():
    x, y = law_pairs()
    with pytest.raises(sim.ArgumentError, match=r"^lr: must be > 0, got -1$"):
        federated.fit(x, y, settings=FederatedConfig(lr=-1))
    with pytest.raises(sim.ArgumentError, match=r"^rounds: must be an integer >= 1, got 0$"):
        federated.fit(x, y, settings=FederatedConfig(rounds=0))
    with pytest.raises(sim.ArgumentError, match=r"^settings: must be a federated.FederatedConfig, got dict .*FederatedConfig\(\*\*settings\)"):
        federated.fit(x, y, settings={"rounds": 1, "local_steps": 5})
    with pytest.raises(sim.ArgumentError, match=r"^cond_cap: must be an integer >= 1, got 0$"):
        federated.fit(x, y, settings=TINY, cond_cap=0)
    with pytest.raises(sim.ArgumentError, match=r"^features: must be one of paper, dynamic, got 'dynamc'$"):
        federated.fit(x, y, "dynamc", settings=TINY)


@pytest.mark.parametrize("where, value, words", [
    ("x", math.nan, r"^x: row 3, column 1 \(dv\) is nan: training pairs must be finite"),
    ("x", math.inf, r"^x: row 3, column 1 \(dv\) is inf"),
    ("y", math.nan, r"^y: row 3 is nan"),
])
def test_fit_names_the_first_non_finite_training_value(where, value, words):
    x, y = law_pairs()
    if where == "x":
        x[3, 1] = value
    else:
        y[3] = value
    with pytest.raises(sim.ArgumentError, match=words):
        federated.fit(x, y, settings=TINY)


def test_fit_and_federate_name_bad_arrays_and_data():
    x, y = law_pairs()
    with pytest.raises(sim.ArgumentError, match=r"^y: must be \(80,\), one target a row of x, got shape \(79,\)$"):
        federated.fit(x, y[:-1], settings=TINY)
    with pytest.raises(sim.ArgumentError, match=r"^x: must be \(n, 4\)"):
        federated.fit(x[:, :3], y, settings=TINY)
    bad = x.copy()
    bad[7, 0] = math.nan
    with pytest.raises(sim.ArgumentError, match=r"^data\['b'\] x: row 7, column 0 \(gap\) is nan"):
        federated.federate({"a": (x, y), "b": (bad, y)}, settings=TINY)
    with pytest.raises(sim.ArgumentError, match=r"^data: must be a dict \{vehicle: \(x, y\)\}, got list"):
        federated.federate([(x, y)], settings=TINY)
    with pytest.raises(sim.ArgumentError, match=r"^data\['a'\]: must be an \(x, y\) pair, got ndarray"):
        federated.federate({"a": x}, settings=TINY)
    with pytest.raises(sim.ArgumentError, match=r"^settings.min_replies: 3 is more than the 1 vehicle"):
        federated.federate({"a": (x, y)}, settings=replace(TINY, min_replies=3))


def test_predict_with_another_width_names_the_inputs(model):
    x, _ = law_pairs(5)
    for predict in (model.predict, model.predict_dist):
        with pytest.raises(sim.ArgumentError, match=r"^x_raw: must be \(n, 4\), one column a model input "
                                                    r"\(gap, dv, speed, leader_accel\), got shape \(5, 3\)$"):
            predict(x[:, :3])
    assert_close(model.predict(x[0]), model.predict(x[:1]))  # one row as a 1-d array


@pytest.mark.parametrize("bad, words", [
    (None, "got None"),
    ({}, "got dict without leader_speed, leader_accel, speed, accel, gap"),
    (np.zeros(5), r"got ndarray of shape \(5,\)"),
])
def test_a_trajectory_that_is_not_one_is_named(model, bad, words):
    for call, argument in ((lambda: federated.rollout(model, bad), "trajectory"),
                           (lambda: federated.speed_rmse(model, bad), "trajectory"),
                           (lambda: federated.training_arrays(bad), "trajectories"),
                           (lambda: federated.training_arrays([flat_trace(), bad]), r"trajectories\[1\]")):
        with pytest.raises(sim.ArgumentError, match=rf"^{argument}: must be a trace \(a sim.Trace, .*\), {words}$"):
            call()


def test_a_trajectory_with_nan_is_named(model):
    with pytest.raises(sim.ArgumentError, match=r"^trajectory: speed\[4\] is nan: a trace's values must be finite$"):
        federated.rollout(model, flat_trace(speed=np.r_[np.full(4, 10.0), np.nan, np.full(45, 10.0)]))
    with pytest.raises(sim.ArgumentError, match=r"^model: must be a driver model .*got LinearACC"):
        federated.rollout(LinearACC(VehicleClass("c", (0.3, 0.6, 0.0), 1.5, 5.0, -4.0, 2.5)), flat_trace())


def test_save_model_refuses_before_writing(model, tmp_path):
    path = tmp_path / "m.pt"
    with pytest.raises(sim.ArgumentError, match=r"^model: must be a driver model .*got str; nothing written"):
        federated.save_model("hello", path)
    with pytest.raises(sim.ArgumentError, match=r"^about\['x'\]: holds a value of type object \(a model file holds plain values"):
        federated.save_model(model, path, about={"x": object()})
    with pytest.raises(sim.ArgumentError, match=r"^about\['runs'\]: holds a value of type ndarray"):
        federated.save_model(model, path, about={"runs": [1, np.zeros(2)]})
    with pytest.raises(sim.ArgumentError, match=r"^about: must be a dict or None, got list"):
        federated.save_model(model, path, about=["vehicle"])
    broken = copy.deepcopy(model)
    params = broken.get_shared()
    params["log_sigma_o"] = np.full_like(params["log_sigma_o"], np.nan)
    broken.set_shared(params)
    with pytest.raises(sim.ArgumentError, match=r"^model: .*load_model would refuse the file; nothing written"):
        federated.save_model(broken, path)
    assert list(tmp_path.iterdir()) == []
    about = {"vehicle": "a", "runs": [1, 2.5, None, True], "notes": {"k": ["v"]}}
    federated.save_model(model, path, about=about)
    assert federated.load_model(path).about == about


def test_calibrate_checks_its_tracks_and_step():
    track = flat_trace()
    with pytest.raises(sim.ArgumentError, match=r"^tracks: is empty: give at least one trace$"):
        sim.calibrate([], DT)
    with pytest.raises(sim.ArgumentError, match=r"^step_length: must be > 0, got 0.0$"):
        sim.calibrate([track], 0.0)
    with pytest.raises(sim.ArgumentError, match=r"^step_length: 0.2 s is not the time step of tracks\[0\] \(0.1 s\)"):
        sim.calibrate([track], 0.2)
    columns = {k: getattr(track, k) for k in ("time", "leader_speed", "leader_accel", "speed", "accel", "gap")}
    with pytest.raises(sim.ArgumentError, match=r"^step_length: 0.1 s is not the time step of tracks\[0\] \(0.2 s\)"):
        sim.calibrate([{**columns, "time": 2 * track.time}], DT)  # a mapping's own step is its time column's
    gap = track.gap.copy()
    gap[5] = np.nan
    with pytest.raises(sim.ArgumentError, match=r"^tracks\[1\]: gap\[5\] is nan: a trace's values must be finite$"):
        sim.calibrate([track, replace(track, gap=gap)], DT)
    for bad, words in ((None, "got None"), ({"speed": track.speed}, "got dict without leader_speed"),
                       (np.zeros(3), r"got ndarray of shape \(3,\)")):
        with pytest.raises(sim.ArgumentError, match=rf"^tracks\[0\]: must be a trace .*{words}"):
            sim.calibrate([bad], DT)
    with pytest.raises(sim.ArgumentError, match=r"^tracks\[0\]: has 1 row\(s\); a trace needs at least 2$"):
        sim.calibrate([track.window(0, 1)], DT)
    with pytest.raises(sim.ArgumentError, match=r"^candidates: is 0 with no init and no prior"):
        sim.calibrate([track], DT, candidates=0)
    with pytest.raises(sim.ArgumentError, match=r"^init\[0\]: must be θ = \(k_s, k_v, k_a, tau, delta, actuator_lag\)"):
        sim.calibrate([track], DT, init=[[0.1, 0.2]])


def test_calibrate_starts_has_the_words_of_its_config_key():
    with pytest.raises(sim.ArgumentError) as from_call:
        sim.calibrate([flat_trace()], DT, starts=0)
    with pytest.raises(sim.ArgumentError) as from_settings:
        PriorConfig(calibration_starts=0)
    assert from_call.value.problem == from_settings.value.problem
    assert from_call.value.argument == "starts"


def test_a_driver_model_is_refused_as_a_controller_with_the_door_named(model):
    with pytest.raises(sim.ArgumentError, match=r"^controller: follower 'gp': a driver model \(GPDriverModel\) is not "
                                                r"a controller: use federated.controller\(model\)$"):
        sim.Follower("gp", model, initial_gap=20.0)
    with pytest.raises(sim.ArgumentError, match=r"^controller: follower 'x': must have reset\(state\) and command"):
        sim.Follower("x", object(), initial_gap=20.0)
    with pytest.raises(sim.ArgumentError, match=r"^initial_gap: follower 'gp': missing: its controller "
                                                r"\(LearnedController\) has no equilibrium_gap.*give initial_gap"):
        sim.Follower("gp", federated.controller(model))
    with pytest.raises(sim.ArgumentError, match=r"^model: must be a driver model"):
        federated.controller(LinearACC(VehicleClass("c", (0.3, 0.6, 0.0), 1.5, 5.0, -4.0, 2.5)))


def test_a_learned_model_drives_in_sumo_through_the_public_names():
    """fit on a LinearACC run, then drive the model in SUMO behind the same leader: closed loop
    behind a given leader is the open-loop rollout that scores it (the same physics, SUMO's positions)."""
    law = VehicleClass("acc", (0.3, 0.6, 0.0), 1.5, 5.0, -4.0, 2.5)
    leader = 12.0 + 3.0 * np.sin(np.arange(150) * DT / 2.0)
    recorded = sim.as_trace(sim.simulate(leader, [sim.Follower("acc", LinearACC(law))], step_length=DT))
    learned = federated.fit(*federated.training_arrays(recorded), mean="linear",
                            settings=FederatedConfig(rounds=2, local_steps=20, batch_size=64))
    follower = sim.Follower("gp", federated.controller(learned), initial_gap=float(recorded.gap[0]),
                            initial_speed=float(recorded.speed[0]), initial_accel=float(recorded.accel[0]))
    run = sim.simulate(leader, [follower], step_length=DT)
    scored = federated.rollout(learned, recorded)
    assert_close(run.speed[:, 0], scored.speed, rtol=1e-9, atol=1e-9)
    assert_close(run.gap[:, 0], scored.gap, rtol=1e-9, atol=1e-9)
    assert 0.0 < np.abs(run.speed[:, 0] - recorded.speed).max() < 0.1  # its own driving, close to the law's


def test_a_recorded_model_table_typo_lists_every_key(tmp_path, results_dir):
    text = RECORDED.read_text().replace('"data/openacc/', f'"{SCENARIOS}/data/openacc/')
    config = tmp_path / "typo.toml"
    config.write_text(text.replace("calibration_starts = 2", "calibration_start = 2"))
    outcome = run_cli(["-m", "federated", "train", config], cwd=REPO)
    every = sorted(f.name for cls in (ModelConfig, PriorConfig) for f in fields(cls))
    check_failure(outcome, 2, [config, "model.calibration_start: unknown key (allowed: " + ", ".join(every) + ")"])
    assert not results_dir.exists()


def test_pyproject_license_is_an_spdx_string_setuptools_reads_without_a_warning():
    from setuptools.config.pyprojecttoml import apply_configuration
    from setuptools.dist import Distribution
    from setuptools.warnings import SetuptoolsDeprecationWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", SetuptoolsDeprecationWarning)
        dist = apply_configuration(Distribution(), REPO / "pyproject.toml")
    assert dist.metadata.license_expression == "MIT"
