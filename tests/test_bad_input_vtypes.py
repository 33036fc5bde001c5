"""``python -m sim export-vtypes`` on bad or stale inputs: the calibrated laws of metrics.json checked as
``[classes]`` are, ``--length`` in its range, stale datasets or laws refused, a test file split into
segments read as the manifest names it. Real SUMO compares each exported vType with its law."""
from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from badinput import check_failure, run_cli, run_inprocess, snapshot
from sim.__main__ import main as sim_main
from sim.config.experiment import load_config
from sim.config.specs import ConfigError, VehicleClass
from sim.recorded import vtypes

CONFIG = """seed = 4
step_length = 0.1

[recorded]
format = "pairs"
train = ["drive.csv"]
test = ["wave.csv"]

[recorded.columns]
time = "t"
vehicle = "car"
run = "run"
speed = "v"
leader_speed = "vl"
gap = "gap"
"""
LAW = {"K": [0.2, 0.6, 0.0], "tau": 1.2, "delta": 4.0, "a_min": -6.0, "a_max": 4.0, "actuator_lag": 0.3}


def pairs_rows(run: str, seconds: float, phase: float) -> list[str]:
    """One recording of car_a behind a leader whose speed swings by 1 m/s (gap from the speed difference)."""
    n = int(round(seconds / 0.1))
    t = np.arange(n) * 0.1
    vl, v = 15 + np.sin(t / 4 + phase), 15 + np.sin((t - 1) / 4 + phase)
    gap = 25 + np.concatenate([[0.0], np.cumsum(((vl - v)[:-1] + (vl - v)[1:]) * 0.05)])
    return [f"{t[k]:.1f},car_a,{run},{v[k]:.6f},{vl[k]:.6f},{gap[k]:.6f}" for k in range(n)]


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    """A pairs experiment whose test file holds two recordings of car_a (two segments), imported by
    ``python -m sim generate``: the folder holding its config and ``results/vt/data``."""
    root = tmp_path_factory.mktemp("vt")
    header = "t,car,run,v,vl,gap"
    (root / "drive.csv").write_text("\n".join([header, *pairs_rows("r1", 60.0, 0.0)]) + "\n")
    (root / "wave.csv").write_text("\n".join([header, *pairs_rows("r1", 40.0, 1.0), *pairs_rows("r2", 35.0, 2.0)])
                                   + "\n")
    (root / "vt.toml").write_text(CONFIG)
    done = run_cli(["-m", "sim", "generate", root / "vt.toml"], env={"DRIVEFED_RESULTS": str(root / "results")})
    assert done.code == 0, done.stderr
    return root


@pytest.fixture
def trained(generated, tmp_path, monkeypatch):
    """A copy of the experiment with a metrics.json as ``make train`` writes it (``calibrated``, ``data.sim_hash``):
    returns (config path, results/vt folder, a function writing metrics.json with car_a's law changed)."""
    shutil.copytree(generated, tmp_path / "exp")
    config, folder = tmp_path / "exp" / "vt.toml", tmp_path / "exp" / "results" / "vt"
    monkeypatch.setenv("DRIVEFED_RESULTS", str(folder.parent))
    sim_hash = load_config(config).sim_hash

    def write_metrics(data_hash: str | None = None, **law) -> None:
        record = {"calibrated": {"car_a": {**LAW, **law}}, "data": {"sim_hash": data_hash or sim_hash}}
        (folder / "metrics.json").write_text(json.dumps(record))

    write_metrics()
    return config, folder, write_metrics


def test_the_test_file_split_into_segments_is_read_as_the_manifest_names_it(trained):
    config, folder, _ = trained
    names = sorted(p.name for p in (folder / "data").glob("car_a__wave*.csv"))
    assert names == ["car_a__wave~s0.csv", "car_a__wave~s1.csv"]  # no car_a__wave.csv
    done = run_inprocess(sim_main, ["export-vtypes", str(config)])
    assert done.code == 0, done.stderr
    car = json.loads((folder / "vtypes.json").read_text())["cars"]["car_a"]
    first, _ = vtypes.recorded_leader(folder / "data" / "car_a__wave~s0.csv")
    assert car["rows"] == first.size == 400 and car["leader_file"] == "wave"  # behind segment 0's leader
    assert car["lag_free"]["speed_rmse"] <= 0.15


@pytest.mark.parametrize("law, key, words", [
    ({"K": [0.2, 0.6]}, "K", "3 numbers"),
    ({"tau": 0.0}, "tau", "> 0"),
    ({"a_min": 2.0}, "a_min", "< 0"),
    ({"a_max": 0.0}, "a_max", "> 0"),
    ({"delta": -1.0}, "delta", ">= 0"),
    ({"actuator_lag": -1.0}, "actuator_lag", ">= 0"),
    ({"K": [0.2, -0.6, 0.0]}, "K", ">= 0"),
    ({"K": [math.nan, 0.6, 0.0]}, "K[0]", "finite"),
])
def test_a_calibrated_law_is_checked_as_a_class_is(trained, law, key, words):
    config, folder, write_metrics = trained
    write_metrics(**law)
    before = snapshot(folder)
    check_failure(run_inprocess(sim_main, ["export-vtypes", str(config)]), 2,
                  [str(folder / "metrics.json"), f"calibrated.car_a.{key}", words], before=before, results=folder)
    with pytest.raises(ConfigError, match=rf"calibrated\.car_a\.{re.escape(key)}: "):
        vtypes.classes_from_metrics(folder / "metrics.json")


@pytest.mark.parametrize("length", ["1e6", "inf", "nan", "0", "-5"])
def test_length_outside_a_vehicles_range_is_refused(trained, length):
    config, folder, _ = trained
    argv = ["export-vtypes", str(config), "--length", length]
    done = (run_cli(["-m", "sim", *argv], env={"DRIVEFED_RESULTS": str(folder.parent)}) if length == "inf"
            else run_inprocess(sim_main, argv))
    check_failure(done, 2, ["--length", "(0, 50] m", length if length != "1e6" else "1000000"])
    assert not list(folder.glob("vtypes*"))


def test_library_refuses_a_length_outside_the_range():
    lead = np.full(50, 15.0)
    vc = VehicleClass(name="c", K=(0.2, 0.6, 0.0), tau=1.2, delta=4.0, a_min=-6.0, a_max=4.0)
    for bad in (math.inf, 1e6, 0.0):
        with pytest.raises(ConfigError, match=r"^length: must be a vehicle length in \(0, 50\] m"):
            vtypes.compare_with_law(vc, lead, 0.1, length=bad)
        with pytest.raises(ConfigError, match=r"^length: "):
            vtypes.vtypes_xml({"c": vc}, "a test", length=bad)


def test_a_config_changed_since_the_data_and_the_training_is_refused(trained):
    config, folder, _ = trained
    config.write_text(config.read_text().replace("seed = 4", "seed = 5"))
    before = snapshot(folder)
    check_failure(run_inprocess(sim_main, ["export-vtypes", str(config)]), 2,
                  [str(folder / "data" / "manifest.json"), "stale datasets", "make scenarios"],
                  before=before, results=folder)


def test_laws_trained_on_other_datasets_are_refused(trained):
    config, folder, write_metrics = trained
    write_metrics(data_hash="0" * 64)  # make scenarios rerun after make train: the laws are of the old data
    before = snapshot(folder)
    check_failure(run_inprocess(sim_main, ["export-vtypes", str(config)]), 2,
                  [str(folder / "metrics.json"), "stale calibrated laws", "make train"], before=before, results=folder)
