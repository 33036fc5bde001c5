"""Your own data end to end: scenarios/own_data (a SUMO platoon written as pairs files with renamed
columns, km/h and ft) through ``python -m sim generate``, ``python -m federated train`` and
``python -m federated replay``; the calibrated Eq. 1-2 parameters recover the generating classes."""
from __future__ import annotations

import gzip
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from sim.recorded import calibration as cal
from sim.config.experiment import load_config

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "scenarios" / "own_data"


def make_example(out_dir: Path) -> list[Path]:
    spec = importlib.util.spec_from_file_location("make_mine", EXAMPLE / "make_mine.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.write_example(out_dir)


def test_own_pairs_data_train_calibrate_and_replay(tmp_path):
    files = make_example(tmp_path / "data")
    header = gzip.decompress(files[0].read_bytes()).decode().splitlines()[0]
    assert header == "t_s,follower_id,run_id,v_follower_kmh,v_leader_kmh,spacing_ft"
    shutil.copy(EXAMPLE / "mine.toml", tmp_path / "mine.toml")
    env = {**os.environ, "DRIVEFED_RESULTS": str(tmp_path / "results")}
    for cmd in (["sim", "generate"], ["federated", "train"], ["federated", "replay"]):
        proc = subprocess.run([sys.executable, "-m", *cmd, str(tmp_path / "mine.toml")], env=env, cwd=REPO,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
    out = tmp_path / "results" / "mine"
    manifest = json.loads((out / "data" / "manifest.json").read_text())
    assert manifest["import"]["format"] == "pairs" and set(manifest["vehicles"]) == {"car_a", "car_b"}
    assert manifest["scenarios"]["waves"]["units"] == {"speed": "km/h", "gap": "ft", "accel": "m/s^2"}
    metrics = json.loads((out / "metrics.json").read_text())
    truth = load_config(EXAMPLE / "platoon.toml")
    for car in ("car_a", "car_b"):
        c = metrics["calibrated"][car]
        got = np.array([*c["K"], c["tau"], c["delta"], c["actuator_lag"]])
        want = cal.effective(truth.vehicle_class(car))
        free = [*cal.FREE, 5]  # k_s, k_v, tau*, delta*, tau_a (k_a is held at 0, as the generating classes')
        np.testing.assert_allclose(got[free], want[free], rtol=0.05, err_msg=car)
        assert metrics["rmse"]["calibrated"][car]["wave"] < 0.01  # m/s over 60 s windows of the test file
    assert {"local", "federated", "personalized", "calibrated"} <= set(metrics["rmse"])
    replay = json.loads((out / "replay.json").read_text())
    assert replay["kind"] == "recorded" and set(replay["vehicles"]) == {"car_a", "car_b"}
    for method, per_car in replay["replay"].items():
        for car, files in per_car.items():
            assert "error" not in files["wave"] and files["wave"]["collisions"] == 0, (method, car)
    assert set(replay["string_stability"]["cars"]) == {"car_a", "car_b"}
