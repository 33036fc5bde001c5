"""Calibrated cars as SUMO vTypes (sim.recorded.vtypes, ``python -m sim export-vtypes``), with real SUMO."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from badinput import REPO, check_failure, run_cli, run_pipeline
from sim.config.specs import ConfigError, VehicleClass
from sim.recorded import vtypes
from sim.sumo.batch import Member, Run, run_batch
from sim.sumo.network import road_network, sumo_binary

DT = 0.1
CAR = VehicleClass(name="CAR", K=(0.2, 0.6, 0.0), tau=1.2, delta=6.0, a_min=-6.0, a_max=4.0)
LAGGED = VehicleClass(name="LAGGED", K=(0.1, 0.4, 0.1), tau=1.0, delta=8.0, a_min=-6.0, a_max=4.0, actuator_lag=0.8)
SMOKE = REPO / "tests" / "data" / "openacc"


def wave(mean: float = 22.0, rows: int = 1200) -> np.ndarray:
    return mean + 4.0 * np.sin(2 * np.pi * np.arange(rows) * DT / 30.0)


@pytest.mark.parametrize("speed, margin", [(8.0, 2.0), (13.0, 75.0 / 13.0 - 5.0), (20.0, 0.0)])
def test_sumo_acc_settles_at_min_gap_plus_headway_plus_its_margin(speed, margin):
    """The law the mapping relies on: SUMO's ACC equilibrium gap is minGap + τ·v + m(v)."""
    run = Run("eq", np.full(1500, speed), (Member("f", vtypes.acc_vtype(CAR)),))
    got = run_batch([run], step_length=DT)[0]
    assert got.speed[-1, 0] == pytest.approx(speed, abs=1e-3)
    assert got.gap[-1, 0] == pytest.approx(CAR.delta + CAR.tau * speed + margin, abs=1e-2)


def test_exported_class_drives_like_the_lag_free_law_and_the_lag_shows():
    lag_free = vtypes.compare_with_law(CAR, wave(), DT)
    assert lag_free["lag_free"]["speed_rmse"] <= 0.02  # above 15 m/s the mapping is exact but for the update rule
    assert lag_free["lag_free"] == lag_free["as_calibrated"]  # CAR has no lag and no k_a
    lagged = vtypes.compare_with_law(LAGGED, wave(), DT)
    assert lagged["lag_free"]["speed_rmse"] <= 0.02
    assert lagged["as_calibrated"]["speed_rmse"] > 5 * lagged["lag_free"]["speed_rmse"]  # what the vType drops


def test_additional_file_loads_in_sumo_without_warnings(tmp_path):
    add = tmp_path / "cars.add.xml"
    add.write_text(vtypes.vtypes_xml({"CAR": CAR, "LAGGED": LAGGED}, "a test"))
    text = add.read_text()
    assert text.count("<vType ") == 2 and 'carFollowModel="ACC"' in text and "actuator lag" in text
    assert re.search(r'id="LAGGED"[^>]*gapControlGainSpace="0\.1"', text)
    done = subprocess.run([sumo_binary("sumo"), "-n", str(road_network(500.0)), "-a", str(add), "--end", "1",
                           "--no-step-log"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "warning" not in (done.stdout + done.stderr).lower(), done.stdout + done.stderr


def test_classes_from_metrics_names_file_and_key(tmp_path):
    with pytest.raises(ConfigError, match=r"metrics\.json: missing: train the experiment first"):
        vtypes.classes_from_metrics(tmp_path / "metrics.json")
    (tmp_path / "metrics.json").write_text(json.dumps({"calibrated": {"CAR": {"K": [0.1, 0.2, 0.0], "tau": 1.0}}}))
    with pytest.raises(ConfigError, match=r"metrics\.json: calibrated\.CAR: missing delta, a_min, a_max, actuator_lag"):
        vtypes.classes_from_metrics(tmp_path / "metrics.json")
    (tmp_path / "metrics.json").write_text(json.dumps({"rmse": {}}))
    with pytest.raises(ConfigError, match=r"calibrated: missing \(only a \[recorded\] experiment"):
        vtypes.classes_from_metrics(tmp_path / "metrics.json")


def test_export_vtypes_of_a_trained_recorded_experiment(tmp_path):
    """generate + train a small recorded experiment, then export: files written, every car compared."""
    for name in ("mixed_dynamic_part7_excerpt.csv.gz", "short_setting_dynamic_part26_excerpt.csv.gz"):
        shutil.copy(SMOKE / name, tmp_path / name)
    text = (SMOKE / "recorded_smoke.toml").read_text()
    text = re.sub(r'methods = \[[^\]]*\]\n', 'methods = ["local"]\n', text, count=1)
    text = re.sub(r"privacy_sweep = .*\n", "", text)
    config = tmp_path / "vt.toml"
    config.write_text(text)
    env = {"DRIVEFED_RESULTS": str(tmp_path / "results"), "DRIVEFED_CACHE": str(tmp_path / "cache")}
    done = run_pipeline(config, ["sim generate", "federated train", "sim export-vtypes"], env)
    out = tmp_path / "results" / "vt"
    record = json.loads((out / "vtypes.json").read_text())
    calibrated = json.loads((out / "metrics.json").read_text())["calibrated"]
    assert set(record["cars"]) == set(calibrated) and record["cars"]
    for car, c in record["cars"].items():
        assert c["vtype"]["tau"] == calibrated[car]["tau"] and c["vtype"]["minGap"] == calibrated[car]["delta"]
        assert c["lag_free"]["speed_rmse"] <= 0.15, car
        assert car in done.stdout
    assert (out / "vtypes.add.xml").read_text().count("<vType ") == len(calibrated)


def test_export_vtypes_refuses_a_simulated_experiment(tmp_path):
    done = run_cli(["-m", "sim", "export-vtypes", REPO / "scenarios" / "smoke" / "smoke.toml"],
                   env={"DRIVEFED_RESULTS": str(tmp_path)})
    check_failure(done, 2, ["smoke.toml", "recorded: missing"])
    assert not list(Path(tmp_path).rglob("vtypes*"))
