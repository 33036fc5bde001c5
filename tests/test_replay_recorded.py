"""``python -m federated replay`` of a [recorded] experiment on the OpenACC excerpts (real SUMO, real models).

The experiment: TESLA_MODELS and TOYOTA_RAV4 train on the mixed_dynamic_part7 excerpt;
TESLA_MODELS is tested on the short_setting_dynamic_part26 excerpt (RAV4 does not follow
there: string stability only). Models: ``local_mean`` trained by the pipeline
(``python -m federated train``), ``calibrated`` fitted here by ``sim.recorded.calibration.calibrate``
(no actuator lag, so the engine's LinearACC run is exactly the calibration's rollout),
and ``pusher``, a GP that predicts +0.3 m/s² everywhere, which must run into the leader.
The calibrated file uses a stand-in ``linear_acc`` model kind (the physics model file of
the training side is not on this branch), registered for the test only.
"""
from __future__ import annotations

import dataclasses

import io
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from federated.__main__ import main as federated_cli
from federated.config import load_setup
from federated.data import read_trajectory
from federated.model import driver_model
from federated.model.driver_model import save_model
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.features import make_feature_spec
from federated.model.gp.gaussian_process import GPSpec
from federated.replay.recorded import replay_file
from federated.replay.recorded_stability import MANOEUVRE
from federated.report.replay_recorded_sections import section_recorded_replay, section_recorded_stability
from federated.report.replay_sections import section_replay, section_stability
from federated.report.results import ExperimentResults
from sim.__main__ import main as sim_cli
from sim.base.atomic import write_atomic
from sim.datasets.trace import as_trace
from sim.recorded.calibration import calibrate, rollout_windows
from sim.config.experiment import VehicleClass
from sim.sumo.controllers import LinearACC
from sim.stability import class_stability

torch.set_num_threads(1)

DATA = Path(__file__).resolve().parent / "data" / "openacc"
TEST_STEM = "short_setting_dynamic_part26_excerpt"
DT = 0.1
PUSH = 0.3  # m/s², the pusher's constant acceleration

CONFIG = f"""\
seed = 2
step_length = 0.1

[recorded]
format = "openacc"
train = ["{DATA / 'mixed_dynamic_part7_excerpt.csv.gz'}"]
test = ["{DATA / f'{TEST_STEM}.csv.gz'}"]
vehicles = ["TESLA_MODELS", "TOYOTA_RAV4"]

[model]
preset = "dynamic"
inputs = ["gap", "dv", "speed", "leader_accel", "accel"]
methods = ["local_mean"]
calibration_starts = 1
residual_scales = [0.0, 0.5]

[federated]
rounds = 2
local_steps = 10

[replay]
platoon_size = 4
settle = 2.0
tail = 10.0
"""


class CalibratedStandIn:
    """The interface of the training side's physics model: ``kind``, ``vehicle_class`` and its ``controller``."""

    kind = "linear_acc"

    def __init__(self, vehicle_class: VehicleClass):
        self.vehicle_class = vehicle_class

    def controller(self, seed: int = 0) -> LinearACC:
        return LinearACC(self.vehicle_class, seed=seed)

    @classmethod
    def from_payload(cls, payload: dict) -> "CalibratedStandIn":
        d = payload["vehicle_class"]
        return cls(VehicleClass(name=payload["name"], **{**d, "K": tuple(d["K"])}))


def pusher(features) -> GPDriverModel:
    """A GP whose prior mean and data say +PUSH m/s² everywhere."""
    model = GPDriverModel(GPSpec(features.dim, "linear", 512), features)
    bias = float(features.standardize_y(np.array([PUSH]))[0])
    params = model.get_shared()
    params["mean_weights"] = np.zeros_like(params["mean_weights"])
    params["mean_weights"][0] = bias
    model.set_shared(params)
    model.condition(np.zeros((4, features.dim)), np.full(4, bias))
    return model


def recorded(exp_dir: Path, car: str, stem: str):
    return read_trajectory(exp_dir / "data" / f"{car}__{stem}.csv", car, stem, DT)


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    root = tmp_path_factory.mktemp("recorded_replay")
    config = root / "tiny_openacc.toml"
    config.write_text(CONFIG)
    results = root / "results"
    exp_dir = results / "tiny_openacc"
    mp = pytest.MonkeyPatch()
    mp.setenv("DRIVEFED_RESULTS", str(results))
    read = driver_model.loader
    mp.setattr(driver_model, "loader", lambda kind: CalibratedStandIn if kind == "linear_acc" else read(kind))
    try:
        assert sim_cli(["generate", str(config)]) == 0
        assert federated_cli(["train", str(config)]) == 0
        features = make_feature_spec("dynamic")
        setup = load_setup(config)
        classes = {}
        for car in ("TESLA_MODELS", "TOYOTA_RAV4"):
            track = as_trace(recorded(exp_dir, car, "mixed_dynamic_part7_excerpt"))
            vc = calibrate([track], DT, name=car, lag=False, starts=2, seed=0).vehicle_class
            classes[car] = vc
            buf = io.BytesIO()
            about = {"experiment": "tiny_openacc", "vehicle": car, "sim_hash": setup.experiment.sim_hash,
                     "model_hash": setup.model_hash}  # as the trained files: replay refuses a stale file
            torch.save({"format": driver_model.FORMAT, "kind": "linear_acc", "name": car,
                        "vehicle_class": vc.as_dict(), "about": {**about, "method": "calibrated"}}, buf)
            write_atomic(exp_dir / "models" / "calibrated" / f"{car}.pt", buf.getvalue())
            save_model(pusher(features), exp_dir / "models" / "pusher" / f"{car}.pt", {**about, "method": "pusher"})
        assert federated_cli(["replay", str(config)]) == 0
        first = (exp_dir / "replay.json").read_bytes()
        assert federated_cli(["replay", str(config)]) == 0
        second = (exp_dir / "replay.json").read_bytes()
    finally:
        mp.undo()
    return SimpleNamespace(exp_dir=exp_dir, record=json.loads(first), first=first, second=second, classes=classes)


def rmse(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def test_calibrated_replay_equals_the_calibration_rollout_from_the_recorded_state(experiment):
    """SUMO closed loop behind the recorded leader = sim.recorded.calibration's own modal rollout (no lag)."""
    rec = recorded(experiment.exp_dir, "TESLA_MODELS", TEST_STEM)
    (roll,) = rollout_windows(experiment.classes["TESLA_MODELS"], [as_trace(rec)], DT, np.inf)
    m = experiment.record["replay"]["calibrated"]["TESLA_MODELS"][TEST_STEM]
    assert m["whole"]["speed_rmse"] == pytest.approx(rmse(roll.speed, rec.speed), rel=1e-4)
    assert m["whole"]["gap_rmse"] == pytest.approx(rmse(roll.gap, rec.gap), rel=1e-4)
    # the 60 s excerpt is one window: headline = whole here (more windows: the next test)
    assert m["windows"]["runs"] == 1 and m["speed_rmse"] == m["whole"]["speed_rmse"]
    assert m["collisions"] == 0 and m["samples"] == rec.speed.size and m["segments"] == 1
    assert 0.05 < m["speed_rmse"] < 2.0


def test_windows_restart_from_the_recorded_state_and_segments_pool(experiment):
    """20 s windows over a file split in two segments: pooled RMSE of the rollouts, one run per window."""
    rec = recorded(experiment.exp_dir, "TESLA_MODELS", TEST_STEM)
    cut = 330
    segs = [dataclasses.replace(rec.window(a, b), segment=i) for i, (a, b) in enumerate([(0, cut), (cut, rec.rows)])]
    vc = experiment.classes["TESLA_MODELS"]
    metrics, traces = replay_file(segs, CalibratedStandIn(vc), DT, seed=0, window=20.0)
    rolls = rollout_windows(vc, segs, DT, 20.0)
    assert metrics["windows"]["runs"] == len(rolls) == 2 + 1  # 33 s → 20 + 13; 27 s → one (27 − 20 < 10)
    ev = np.concatenate([r.speed - r.track.speed for r in rolls])
    eg = np.concatenate([r.gap - r.track.gap for r in rolls])
    assert metrics["speed_rmse"] == pytest.approx(float(np.sqrt(np.mean(ev ** 2))), rel=1e-6)
    assert metrics["gap_rmse"] == pytest.approx(float(np.sqrt(np.mean(eg ** 2))), rel=1e-6)
    whole = rollout_windows(vc, segs, DT, np.inf)
    for run, roll in zip(traces, whole):
        np.testing.assert_allclose(run["speed"], roll.speed, atol=1e-6)
    assert metrics["segments"] == 2 and metrics["samples"] == rec.speed.size
    # windows restart from the recorded gap: they track it more closely than the drifting whole segments
    assert metrics["gap_rmse"] < metrics["whole"]["gap_rmse"]


def test_pusher_collides_where_the_recorded_leader_says(experiment):
    rec = recorded(experiment.exp_dir, "TESLA_MODELS", TEST_STEM)
    k = np.arange(rec.speed.size)
    v = rec.speed[0] + PUSH * k * DT
    gap = rec.gap[0] + np.concatenate([[0.0], np.cumsum((rec.leader_speed[1:] + rec.leader_speed[:-1]) / 2
                                                        - (v[1:] + v[:-1]) / 2) * DT])
    expected = float(np.flatnonzero(gap < 0)[0] * DT)
    m = experiment.record["replay"]["pusher"]["TESLA_MODELS"][TEST_STEM]
    assert m["collisions"] == 1 and m["first_collision_segment"] == 0
    assert m["first_collision"] == pytest.approx(expected, abs=0.15)
    assert m["min_gap"] < 0 and m["min_ttc"] == 0.0
    assert m["windows"]["collisions"] == 1


def test_true_entry_is_the_recorded_cars_own_safety(experiment):
    rec = recorded(experiment.exp_dir, "TESLA_MODELS", TEST_STEM)
    t = experiment.record["true"]["TESLA_MODELS"][TEST_STEM]
    assert t["min_gap"] == pytest.approx(rec.gap.min(), rel=1e-5)
    assert t["collisions"] == 0 and t["first_collision"] is None
    closing = rec.speed - rec.leader_speed
    assert t["min_ttc"] == pytest.approx(np.min(rec.gap[closing > 1e-9] / closing[closing > 1e-9]), rel=1e-5)
    assert t["max_abs_jerk"] == pytest.approx(np.max(np.abs(np.diff(rec.speed, 2))) / DT**2, rel=1e-5)
    assert list(experiment.record["true"]) == ["TESLA_MODELS"]  # RAV4 has no test file


def test_learned_model_replays_from_the_recorded_speed(experiment):
    m = experiment.record["replay"]["local_mean"]["TESLA_MODELS"][TEST_STEM]
    assert "error" not in m and np.isfinite(m["speed_rmse"]) and np.isfinite(m["gap_rmse"])
    assert experiment.record["methods"] == ["calibrated", "local_mean", "pusher"]  # config.METHOD_ORDER, then by name
    assert experiment.record["kind"] == "recorded" and experiment.record["preset"] == "dynamic"


def test_string_stability_per_car(experiment):
    st = experiment.record["string_stability"]
    assert st["manoeuvre"] == MANOEUVRE and st["platoon_size"] == 4
    assert sorted(st["cars"]) == ["TESLA_MODELS", "TOYOTA_RAV4"]  # a car without test files too
    for car, c in st["cars"].items():
        vc = experiment.classes[car]
        a = class_stability(vc)
        assert c["analytic"]["string_stable"] == a.string_stable
        assert c["analytic"]["peak_gain"] == pytest.approx(a.peak_gain, rel=1e-5)
        assert c["initial_gap"] == pytest.approx(vc.equilibrium_gap(MANOEUVRE["speed_high"]), rel=1e-5)
        e = c["empirical"]
        assert len(e["amplitudes"]) == 4 and e["amplitude_ratio"] > 0
        if e["collisions"] == 0:
            assert e["string_stable"] == (e["amplitude_ratio"] <= 1 + st["tolerance"])
    for method in ("local_mean", "pusher"):
        for car in ("TESLA_MODELS", "TOYOTA_RAV4"):
            e = st["learned"][method][car]
            assert e["initial_gap_from"] == "calibrated equilibrium"
            assert e["calibrated_string_stable"] == st["cars"][car]["empirical"]["string_stable"]
    # a platoon of pushers accelerates into the leader: every follower collides, nothing is stable
    push = st["learned"]["pusher"]["TESLA_MODELS"]
    assert not push["string_stable"] and push["collided"] == 4
    assert "calibrated" not in st["learned"]


def test_deterministic_figures_and_report(experiment):
    assert experiment.first == experiment.second
    figures = sorted(p.name for p in (experiment.exp_dir / "figures" / "replay").iterdir())
    assert figures == [f"TESLA_MODELS__{TEST_STEM}.png"]
    results = ExperimentResults(experiment.exp_dir)
    assert section_replay(results) is None and section_stability(results) is None
    text = section_recorded_replay(results)
    assert f"### {TEST_STEM}" in text and "| recorded car | TESLA_MODELS |" in text
    assert "| pusher | TESLA_MODELS |" in text and "**1** (first at" in text
    assert f"figures/replay/TESLA_MODELS__{TEST_STEM}.png" in text
    stability = section_recorded_stability(results)
    assert "| TOYOTA_RAV4 | [" in stability and "Makridis et al. (2021)" in stability
    report = (experiment.exp_dir / "report.md").read_text()
    assert "## String stability per car" in report and "## Closed-loop replay in SUMO behind the recorded leaders" in report


def test_bad_input_is_one_message_naming_the_file(write_config, results_dir, capsys):
    config = write_config(CONFIG, name="unprepared")
    assert federated_cli(["replay", str(config)]) == 2
    assert f"{results_dir / 'unprepared' / 'data' / 'manifest.json'}: manifest missing" in capsys.readouterr().err
    assert sim_cli(["generate", str(config)]) == 0
    capsys.readouterr()
    assert federated_cli(["replay", str(config)]) == 2
    err = capsys.readouterr().err
    assert "unprepared/models" in err and "make train" in err
    manifest = results_dir / "unprepared" / "data" / "manifest.json"
    m = json.loads(manifest.read_text())
    m["files"][f"TESLA_MODELS__{TEST_STEM}.csv"]["segment"] = -1
    manifest.write_text(json.dumps(m))
    assert federated_cli(["replay", str(config)]) == 2
    assert f"files.TESLA_MODELS__{TEST_STEM}.csv.segment: must be an integer >= 0" in capsys.readouterr().err
    assert not (results_dir / "unprepared" / "replay.json").exists()


def test_calibrated_table_shows_each_cars_platoon_verdict_from_replay_json(experiment):
    from federated.report.recorded_sections import section_calibrated

    text = section_calibrated(ExperimentResults(experiment.exp_dir))
    cars = experiment.record["string_stability"]["cars"]
    assert cars and "run `make replay`" not in text
    for car, entry in cars.items():
        e = entry["empirical"]
        verdict = "stable" if e["string_stable"] else "**unstable**"
        assert f"{verdict} (ratio {e['amplitude_ratio']:.3g})" in text, car
