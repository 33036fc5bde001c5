"""``python -m federated replay`` end to end on a small experiment (real SUMO, real GP models)."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from federated.__main__ import main as federated_cli
from federated.config import load_setup
from federated.federation.client import ClientSettings, VehicleClient
from federated.model.features import make_feature_spec, training_pairs
from federated.model.gp.gaussian_process import GPSpec
from federated.model.driver_model import save_model
from federated.model.kinds.gp_driver import GPDriverModel
from federated.replay.safety import max_abs_jerk, min_time_to_collision
from federated.report.replay_sections import section_replay, section_stability
from federated.report.results import ExperimentResults
from federated.model.gp.training import SGDSettings
from sim.config.experiment import load_config
from sim.sumo.controllers import LinearACC
from sim.sumo.engine import Follower, simulate
from sim.sumo.profiles import leader_speeds

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
CONFIG = """\
seed = 5
step_length = 0.1
test = ["wave"]

[profiles.wave]
kind = "oscillation"
speed_high = 15.0
speed_low = 5.0
decel_rate = 1.0
accel_rate = 1.0
cruise_before = 5.0
hold_low = 5.0
duration = 30.0

[classes.aggressive]
K = [0.01, 10.0, -0.01]
tau = 0.5
delta = 5.0
a_min = -5.0
a_max = 3.0

[classes.passive]
K = [10.0, 0.01, -0.01]
tau = 2.5
delta = 7.0
a_min = -5.0
a_max = 3.0

[vehicles.agg]
class = "aggressive"
train = ["wave"]

[vehicles.pas]
class = "passive"
train = ["wave"]

[model]
preset = "dynamic"

[replay]
platoon_size = 4
settle = 2.0
tail = 15.0
"""


def cruise_model(features) -> GPDriverModel:
    """A GP that learned only cruising: prior mean 0, conditioned on zero accelerations."""
    model = GPDriverModel(GPSpec(features.dim, "linear", 512), features)
    model.condition(np.zeros((4, features.dim)), np.zeros(4))
    return model


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    """Config + models/<method>/<vehicle>.pt in a tmp results folder: a trained GP and a cruiser."""
    root = tmp_path_factory.mktemp("replay")
    config = root / "tiny.toml"
    config.write_text(CONFIG)
    exp = load_config(config)
    features = make_feature_spec("dynamic")
    leader = leader_speeds(exp.profiles["wave"], 0.1)
    models_dir = root / "results" / "tiny" / "models"
    setup = load_setup(config)

    def about(method, vehicle):
        return {"experiment": "tiny", "vehicle": vehicle, "method": method, "preset": "dynamic",
                "sim_hash": exp.sim_hash, "model_hash": setup.model_hash}
    for vehicle in exp.vehicles:
        vc = exp.vehicle_class(vehicle)
        run = simulate(leader, [Follower(vehicle, LinearACC(vc))], step_length=0.1)
        cols = SimpleNamespace(gap=run.gap[:, 0], speed=run.speed[:, 0], leader_speed=run.leader_speed,
                               accel=run.accel[:, 0], leader_accel=run.leader_accel)
        x, y = training_pairs(features, cols, 0.1)
        template = GPDriverModel(GPSpec(features.dim, "linear", 512), features)
        client = VehicleClient(vehicle, template, features.standardize_x(x), features.standardize_y(y),
                               ClientSettings(local_steps=25, sgd=SGDSettings(lr=0.05, batch_size=128), seed=1))
        save_model(client.train_local(3), models_dir / "personalized_mean" / f"{vehicle}.pt",
                   about("personalized_mean", vehicle))
        save_model(cruise_model(features), models_dir / "cruiser" / f"{vehicle}.pt", about("cruiser", vehicle))
    return SimpleNamespace(root=root, config=config, results=root / "results", exp_dir=root / "results" / "tiny")


@pytest.fixture(scope="module")
def replayed(experiment):
    """The replay run twice: in this process, then as ``replay --jobs 2`` beside a config without
    models (a worker process each; the other's failure does not stop it)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("DRIVEFED_RESULTS", str(experiment.results))
    try:
        code = federated_cli(["replay", str(experiment.config)])
        first = (experiment.exp_dir / "replay.json").read_bytes()
        assert code == 0
    finally:
        mp.undo()
    untrained = experiment.root / "untrained.toml"
    untrained.write_text(CONFIG)
    again = subprocess.run([sys.executable, "-m", "federated", "replay", "--jobs", "2", str(untrained),
                            str(experiment.config)], cwd=REPO, capture_output=True, text=True, timeout=300,
                           env={**os.environ, "DRIVEFED_RESULTS": str(experiment.results)})
    assert again.returncode == 2, again.stderr
    assert "untrained" in again.stderr and again.stdout.startswith("tiny: wrote "), (again.stdout, again.stderr)
    record = json.loads(first)
    return SimpleNamespace(record=record, first=first, second=(experiment.exp_dir / "replay.json").read_bytes())


def test_learned_models_replay_close_to_truth(replayed):
    for vehicle in ("agg", "pas"):
        m = replayed.record["replay"]["personalized_mean"][vehicle]["wave"]
        assert m["collisions"] == 0 and m["first_collision"] is None
        assert m["speed_rmse"] < 0.05 and m["gap_rmse"] < 0.2
        truth = replayed.record["true"][vehicle]["wave"]
        assert truth["collisions"] == 0 and truth["min_gap"] > 0
        assert m["min_gap"] == pytest.approx(truth["min_gap"], abs=0.3)


def test_collision_during_replay_is_reported_not_a_crash(replayed):
    """A model that only learned to cruise keeps 15 m/s while the leader brakes to 5 m/s."""
    for vehicle, gap0 in (("agg", 0.5 * 15 + 5), ("pas", 2.5 * 15 + 7)):
        m = replayed.record["replay"]["cruiser"][vehicle]["wave"]
        assert m["collisions"] == 1
        assert m["min_gap"] < 0
        # constant 15 m/s behind the wave: the gap shrinks by (t − 5)²/2 m during the 1 m/s² ramp
        expected = 5.0 + np.sqrt(2 * gap0)
        assert m["first_collision"] == pytest.approx(expected, abs=0.25)
        assert m["speed_rmse"] > 1.0
        assert m["min_ttc"] is not None and m["min_ttc"] < 1.0


def test_string_stability_record(replayed):
    st = replayed.record["string_stability"]
    assert st["scenario"] == "wave" and st["platoon_size"] == 4
    for name in ("aggressive", "passive"):
        c = st["classes"][name]
        assert c["analytic"]["string_stable"] and c["empirical"]["string_stable"]
        assert len(c["empirical"]["amplitudes"]) == 4
    learned = st["learned"]["personalized_mean"]
    assert learned["agg"]["matches_true"] and learned["pas"]["matches_true"]
    assert learned["pas"]["amplitude_ratio"] == pytest.approx(st["classes"]["passive"]["empirical"]["amplitude_ratio"], abs=0.02)
    # the cruiser platoon rams the braking leader: not string-stable, mismatching the truth
    assert not st["learned"]["cruiser"]["agg"]["string_stable"]
    assert not st["learned"]["cruiser"]["agg"]["matches_true"]
    assert st["learned"]["cruiser"]["agg"]["collided"] == 4  # each cruiser runs into the wreck ahead


def test_replay_is_deterministic_and_writes_figures(replayed, experiment):
    assert replayed.first == replayed.second
    figures = sorted(p.name for p in (experiment.exp_dir / "figures" / "replay").iterdir())
    assert figures == ["agg__wave.png", "pas__wave.png"]
    assert not list(experiment.exp_dir.glob(".*.tmp")) and not list((experiment.exp_dir / "figures").glob(".*"))


def test_report_sections_render_replay_json(replayed, experiment):
    text = section_replay(ExperimentResults(experiment.exp_dir))
    assert "| cruiser | agg |" in text and "**1** (first at" in text
    assert "figures/replay/agg__wave.png" in text
    assert "best personalized method `personalized_mean`" in text
    assert re.search(r"\| wave \| pas \| passive \| in \| yes \(0\.0\d\d\) \| yes \| yes \(ratio 0\.\d+\) \|", text)
    stability = section_stability(ExperimentResults(experiment.exp_dir))
    assert "| aggressive | [0.0100, 10.000, -0.01] | 0.50 | 0.00 |" in stability  # law_parameters.law_value
    assert "| personalized_mean | pas | passive |" in stability


def test_missing_models_is_a_clear_error(write_config, results_dir, capsys):
    config = write_config(CONFIG, name="untrained")
    assert federated_cli(["replay", str(config)]) == 2
    err = capsys.readouterr().err
    assert "untrained/models" in err and "make train" in err
    assert not (results_dir / "untrained" / "replay.json").exists()


def test_unknown_replay_key_names_file_and_key(write_config, results_dir, capsys):
    config = write_config(CONFIG.replace("platoon_size = 4", "platoon_sise = 4"), name="typo")
    assert federated_cli(["replay", str(config)]) == 2
    err = capsys.readouterr().err
    assert "typo.toml" in err and "replay.platoon_sise" in err


def test_ttc_and_jerk_definitions():
    gap = np.array([10.0, 8.0, 6.0, 5.0])
    speed = np.array([12.0, 12.0, 11.0, 10.0])
    leader = np.array([10.0, 10.0, 10.0, 10.0])
    assert min_time_to_collision(gap, speed, leader) == pytest.approx(4.0)  # 8 m at 2 m/s; 6 m at 1 m/s: 6 s
    assert min_time_to_collision(gap, leader, speed) is None
    assert max_abs_jerk(np.array([0.0, 0.0, 0.1, 0.3]), 0.1) == pytest.approx(10.0)
