"""Replay of a sampled fleet: native (SUMO-stepped) truth runs, the seeded family-stratified sample.

Real SUMO throughout: datasets by ``python -m sim generate``, replay by ``python -m federated replay``.
"""
from __future__ import annotations

import csv
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from federated.__main__ import main as federated_cli
from federated.config import load_setup
from federated.data import load_experiment
from federated.federation.builders import client_settings, make_template, vehicle_arrays
from federated.federation.client import VehicleClient
from federated.model.driver_model import save_model
from federated.replay.sample import replay_vehicles
from federated.replay.truth import native_run, start_gap
from federated.report.fleet_sections import section_replay_sample
from federated.report.replay_sections import section_stability
from federated.report.results import ExperimentResults
from sim.__main__ import main as sim_cli
from sim.config.experiment import load_config
from sim.sumo.native import NativeClass
from sim.datasets.pairs import pair_seed
from sim.sumo.profiles import leader_speeds

torch.set_num_threads(1)

CONFIG = """\
seed = 3
step_length = 0.1
test = ["wave"]

[profiles.wave]
kind = "oscillation"
speed_high = 14.0
speed_low = 6.0
decel_rate = 1.0
accel_rate = 1.0
cruise_before = 3.0
hold_low = 3.0
duration = 25.0

[fleet]
size = 6
seed = 2
[fleet.families.law]
share = 0.5
k_s = { uniform = [0.2, 0.4] }
k_v = { uniform = [0.5, 0.8] }
k_a = 0.0
tau = { uniform = [1.2, 1.6] }
delta = 5.0
a_min = -5.0
a_max = 3.0
[fleet.families.idm]
share = 0.5
model = "sumo"
car_follow_model = "IDM"
accel = { uniform = [1.2, 1.8] }
tau = { uniform = [1.0, 1.4] }
[fleet.scenarios]
train = ["wave"]

[model]
preset = "dynamic"
methods = ["local_mean"]

[federated]
rounds = 2
local_steps = 10

[replay]
sample = 2
platoon_size = 3
settle = 2.0
tail = 10.0
"""


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """Datasets from SUMO, a local_mean model per vehicle, replay run twice."""
    root = tmp_path_factory.mktemp("fleet_replay")
    config = root / "fleetrep.toml"
    config.write_text(CONFIG)
    mp = pytest.MonkeyPatch()
    mp.setenv("DRIVEFED_RESULTS", str(root / "results"))
    try:
        assert sim_cli(["generate", "--jobs", "1", str(config)]) == 0
        setup = load_setup(config)
        data = load_experiment(setup.data_dir, "fleetrep")
        template = make_template(setup, "linear")
        exp_dir = root / "results" / "fleetrep"
        for v, vd in data.vehicles.items():
            z, t = vehicle_arrays(setup.features, vd)
            model = VehicleClient(v, template, z, t, client_settings(setup.fed)).train_local(setup.fed.rounds)
            save_model(model, exp_dir / "models" / "local_mean" / f"{v}.pt",
                       {"experiment": "fleetrep", "vehicle": v, "method": "local_mean", "preset": "dynamic",
                        "sim_hash": setup.experiment.sim_hash, "model_hash": setup.model_hash})
        assert federated_cli(["replay", str(config)]) == 0
        first = (exp_dir / "replay.json").read_bytes()
        assert federated_cli(["replay", str(config)]) == 0
        second = (exp_dir / "replay.json").read_bytes()
    finally:
        mp.undo()
    return SimpleNamespace(config=config, exp=setup.experiment, exp_dir=exp_dir, record=json.loads(first),
                           first=first, second=second)


def _column(path, name):
    with open(path) as fh:
        return np.array([float(row[name]) for row in csv.DictReader(fh)])


def test_native_truth_run_is_the_recorded_run(fleet):
    """SUMO's own IDM re-driven for replay reproduces its dataset; the linear law's through LinearACC."""
    exp = fleet.exp
    native = [v for v in exp.vehicles if isinstance(exp.vehicle_class(v), NativeClass)]
    assert native
    leader = leader_speeds(exp.profiles["wave"], exp.step_length)
    for v in native:
        run = native_run(leader, v, exp.vehicle_class(v), exp.step_length, pair_seed(exp.seed, v, "wave"))
        csv_path = fleet.exp_dir / "data" / f"{v}__wave.csv"
        np.testing.assert_allclose(run.speed[:, 0], _column(csv_path, "speed"), atol=1e-5)
        np.testing.assert_allclose(run.gap[:, 0], _column(csv_path, "gap"), atol=1e-5)
        assert start_gap(exp.vehicle_class(v), leader[0]) == pytest.approx(float(_column(csv_path, "gap")[0]), abs=1e-5)
    for v in fleet.record["vehicles"]:
        truth = fleet.record["true"][v]["wave"]
        assert truth["collisions"] == 0
        assert truth["min_gap"] == pytest.approx(float(_column(fleet.exp_dir / "data" / f"{v}__wave.csv", "gap").min()),
                                                 abs=1e-4)


def test_sample_is_stratified_seeded_and_recorded(fleet):
    rec = fleet.record
    assert rec["sample"]["fleet_size"] == 6 and rec["sample"]["size"] == 2
    fams = rec["sample"]["families"]
    assert sorted(fams) == ["idm", "law"] and all(len(vs) == 1 for vs in fams.values())
    chosen = sorted(v for vs in fams.values() for v in vs)
    assert sorted(rec["vehicles"]) == chosen == sorted(rec["replay"]["local_mean"]) == sorted(rec["true"])
    assert replay_vehicles(fleet.exp, 2) == replay_vehicles(load_config(fleet.config), 2)
    assert len(replay_vehicles(fleet.exp, 5)) == 5 and replay_vehicles(fleet.exp, 99) == tuple(fleet.exp.vehicles)
    assert fleet.first == fleet.second  # byte-identical for a seed


def test_native_class_stability_is_empirical_only(fleet):
    classes = fleet.record["string_stability"]["classes"]
    assert sorted(classes) == sorted(rec_class["class"] for rec_class in fleet.record["vehicles"].values())
    idm = next(c for c in classes.values() if c["parameters"]["model"] == "sumo")
    assert idm["analytic"] is None
    assert len(idm["empirical"]["amplitudes"]) == 3 and idm["empirical"]["amplitude_ratio"] > 0
    law = next(c for c in classes.values() if "K" in c["parameters"])
    assert law["analytic"]["peak_gain"] > 0
    assert set(fleet.record["string_stability"]["learned"]["local_mean"]) == set(fleet.record["vehicles"])


def test_report_counts_sample_collisions(fleet):
    text = section_replay_sample(ExperimentResults(fleet.exp_dir))
    assert "2 of 6 vehicles" in text and "| true controller | 0 (0) | 0 (0) | 0 (0) |" in text
    assert "| `local_mean` |" in text
    stability = section_stability(ExperimentResults(fleet.exp_dir))
    assert "| SUMO IDM |" in stability


def test_bad_sample_value_names_key(fleet, tmp_path, capsys, monkeypatch):
    bad = tmp_path / "fleetrep.toml"
    bad.write_text(CONFIG.replace("sample = 2", "sample = 0"))
    monkeypatch.setenv("DRIVEFED_RESULTS", str(fleet.exp_dir.parent))
    assert federated_cli(["replay", str(bad)]) == 2
    assert "replay.sample" in capsys.readouterr().err


def test_exp4_ships_a_fleet_with_learning_and_replay_tables():
    """scenarios/exp4_fleet.toml: ≥ 200 vehicles, ≥ 3 families (one SUMO-native), the methods the
    learning curves compare, and a replay sample that covers every family."""
    from pathlib import Path

    from federated.config import parse_replay

    path = Path(__file__).resolve().parents[1] / "scenarios" / "exp4_fleet.toml"
    setup = load_setup(path)
    exp = setup.experiment
    families = {name: model for name, _, model, _ in exp.fleet.families}
    assert len(exp.vehicles) >= 200 and len(families) >= 3 and "sumo" in families.values()
    assert setup.model.preset == "dynamic"
    assert {"local", "pooled", "federated", "federated_mean", "personalized", "personalized_mean"} <= set(setup.model.methods)
    settings = parse_replay(exp.extra.get("replay"), exp)
    chosen = replay_vehicles(exp, settings.sample)
    fleet_of = dict(exp.fleet.vehicle_family)
    assert len(chosen) == settings.sample and {fleet_of[v] for v in chosen} == set(families)
