"""The real-data experiment end to end on the OpenACC excerpts: `python -m sim generate` →
`python -m federated train` (tests/data/openacc/recorded_smoke.toml: trains on one excerpt,
tests on the other, a short schedule)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from federated.model.driver_model import load_model
from federated.model.kinds.physics_model import PhysicsDriverModel

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "tests" / "data" / "openacc" / "recorded_smoke.toml"
SCORES = {"speed_rmse_whole", "gap_rmse_whole", "speed_rmse_windows", "gap_rmse_windows", "crashes_whole",
          "crashes_windows", "windows"}


def test_recorded_experiment_end_to_end(tmp_path):
    env = {**os.environ, "DRIVEFED_RESULTS": str(tmp_path)}
    for cmd in (["sim", "generate"], ["federated", "train"]):
        proc = subprocess.run([sys.executable, "-m", *cmd, str(CONFIG)], env=env, cwd=REPO, capture_output=True,
                              text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
    out = tmp_path / "recorded_smoke"
    metrics = json.loads((out / "metrics.json").read_text())
    methods = {"calibrated", "local", "pooled", "federated", "personalized", "federated_mean", "personalized_mean"}
    assert set(metrics["recorded"]) == methods and set(metrics["rmse"]) == methods
    test_cars = {car for car, spec in metrics["settings"]["vehicles"].items() if spec["test"]}
    assert test_cars and set(metrics["recorded"]["calibrated"]) == test_cars
    for method, per_car in metrics["recorded"].items():
        for car, files in per_car.items():
            for stem, entry in files.items():
                assert set(entry) == SCORES
                assert metrics["rmse"][method][car][stem] == entry["speed_rmse_windows"]  # the headline
    cars = set(metrics["settings"]["vehicles"])
    assert set(metrics["calibrated"]) == cars
    assert {"K", "tau", "delta", "actuator_lag", "residual_std", "peak_gain", "string_stable"} <= set(
        metrics["calibrated"]["TESLA_MODELS"])
    assert set(metrics["residual_scale"]["personalized"]) == cars
    assert metrics["settings"]["prior"]["prior"] == "calibrated"
    cal = load_model(out / "models" / "calibrated" / "TESLA_MODELS.pt")
    assert isinstance(cal, PhysicsDriverModel)
    assert abs(cal.vehicle_class.K[0] / metrics["calibrated"]["TESLA_MODELS"]["K"][0] - 1) < 1e-5
    pers = load_model(out / "models" / "personalized" / "TESLA_MODELS.pt")
    assert pers.kind == "gp_physics" and pers.residual_scale == metrics["residual_scale"]["personalized"]["TESLA_MODELS"]
    report = (out / "report.md").read_text()
    for title in ("## Recorded cars", "## Checks against the calibrated law", "## Calibrated Eq. 1-2 per car", "## Residual scale"):
        assert title in report
    assert list((out / "figures" / "recorded").glob("*.png"))
    unc = metrics["uncertainty"]  # issue 10 on recorded data: per test file, calibrated included
    assert set(unc) == methods and set(unc["calibrated"]) == test_cars
    for method, per_car in unc.items():
        for car, files in per_car.items():
            assert set(files) == set(metrics["recorded"][method][car])
            for entry in files.values():
                assert 0 <= entry["one_step"]["coverage_95"] <= 1 and entry["rollout"]["window"] == 60
                assert 0 <= entry["rollout"]["inside_5_95"] <= 1 and entry["rollout"]["samples"] == 20
    assert "## Predictive uncertainty" in report and "## Expected behaviour of the predictive uncertainty" in report
    sweep = metrics["privacy"]["sweep"]  # the config's tiny privacy sweep (tests/test_privacy_recorded.py)
    assert sweep["non_private"] == {m: metrics["rmse"][m] for m in ("federated", "personalized")}
    assert "## Differential privacy" in report and "| z | ε (RDP) | ε (exact) | noise std on θ̂ | `federated` |" in report
    assert "`personalized` beats `calibrated`" in report and "Non-private references" in report
    assert (out / "figures" / "uncertainty" / "reliability.png").exists()
    # recalibration on training-file folds (federated.model.selection.recalibration): beside the raw scores
    recal = metrics["recalibration"]
    assert set(recal) == methods and all(set(per_car) == cars for per_car in recal.values())
    for method, per_car in unc.items():
        for car, files in per_car.items():
            fit = recal[method][car]
            assert fit["rule"] == "student_t_mle" and fit["scale"] > 0 and fit["folds"] == 2 and fit["points"] > 0
            assert fit["nu"] is None or 1 <= fit["nu"] <= 100
            for entry in files.values():
                new = entry["one_step_recalibrated"]
                assert set(new) == set(entry["one_step"]) and new["points"] == entry["one_step"]["points"]
                assert 0 <= new["coverage_95"] <= 1 and new["width_95"] > 0
    assert "recalibrated" in report


def test_prior_keys_are_checked(tmp_path):
    import pytest
    from sim.config.experiment import ConfigError
    from federated.config import load_setup

    text = CONFIG.read_text().replace('"mixed_dynamic', f'"{CONFIG.parent}/mixed_dynamic').replace(
        '"short_setting', f'"{CONFIG.parent}/short_setting')
    path = tmp_path / "rec.toml"
    path.write_text(text)
    assert load_setup(path).prior.residual_scale == "per_car"
    path.write_text(text.replace('residual_scale = "per_car"', 'residual_scale = "sometimes"'))
    with pytest.raises(ConfigError, match=r"rec\.toml: model\.residual_scale: must be per_car, fleet or a number"):
        load_setup(path)
    path.write_text(text.replace('residual_scale = "per_car"', 'residual_scale = 0.5'))
    assert load_setup(path).prior.residual_scale == 0.5
    smoke = (REPO / "scenarios" / "smoke" / "smoke.toml").read_text()
    (tmp_path / "sim.toml").write_text(smoke + '\n[model]\nprior = "calibrated"\n')
    with pytest.raises(ConfigError, match=r"model\.prior: only an experiment on \[recorded\] data"):
        load_setup(tmp_path / "sim.toml")
