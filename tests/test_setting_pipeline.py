"""`calibrated_setting` through `python -m federated train` on a copy of the small recorded config
(trained on the short-setting excerpt, tested on the mixed one, whose cars' settings are unknown)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from federated.model.driver_model import load_model
from federated.model.kinds.setting_gp import SettingGPModel
from federated.model.kinds.setting_law import SettingLawModel

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data" / "openacc"
CONFIG = """seed = 3
step_length = 0.1

[recorded]
format = "openacc"
train = ["{data}/short_setting_dynamic_part26_excerpt.csv.gz"]
test = ["{data}/mixed_dynamic_part7_excerpt.csv.gz"]

[model]
preset = "dynamic"
inputs = ["gap", "dv", "speed", "leader_accel", "accel"]
methods = ["local", "federated", "personalized"]
cond_cap = 32
prior = "calibrated"
residual_scale = "per_car"
residual_scales = [0.0, 0.5]
calibration_starts = 1
setting_law = true

[federated]
rounds = 1
local_steps = 2
batch_size = 32
personalization_steps = 2
"""


def test_setting_law_in_metrics_and_report(tmp_path):
    cfg = tmp_path / "setting_smoke.toml"
    cfg.write_text(CONFIG.format(data=DATA))
    env = {**os.environ, "DRIVEFED_RESULTS": str(tmp_path / "results")}
    for cmd in (["sim", "generate"], ["federated", "train"]):
        proc = subprocess.run([sys.executable, "-m", *cmd, str(cfg)], env=env, cwd=REPO, capture_output=True,
                              text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
    out = tmp_path / "results" / "setting_smoke"
    metrics = json.loads((out / "metrics.json").read_text())
    assert "calibrated_setting" in metrics["rmse"] and "calibrated_setting" in metrics["recorded"]
    # its predictive on the unknown-setting test file: the calibrated law's mean, its own residual σ
    unc = metrics["uncertainty"]
    for method in ("calibrated_setting", "personalized_setting"):
        got = unc[method]["TESLA_MODELS"]["mixed_dynamic_part7_excerpt"]
        assert got["one_step"]["points"] == unc["calibrated"]["TESLA_MODELS"]["mixed_dynamic_part7_excerpt"]["one_step"]["points"]
        assert {"rollout", "one_step_recalibrated"} <= set(got) and method in metrics["recalibration"]
    rec = metrics["setting_law"]
    assert rec["reference"] == "short" and rec["transfer_folds"] == {}
    car = "TESLA_MODELS"
    assert rec["cars"][car]["train_settings"] == ["short"]
    assert rec["cars"][car]["test_files"] == {"mixed_dynamic_part7_excerpt": "unknown"}
    # the pull toward the fleet: ω one of the grid, chosen from folds of every car's training files
    assert rec["omega"] in rec["omegas"] and set(rec["omega_folds"]) == set(rec["cars"])
    assert set(rec["cars"][car]["sent"]) == {"theta", "log_scales"}
    # an unknown setting drives the car's calibrated law: the same scores
    assert metrics["recorded"]["calibrated_setting"][car] == metrics["recorded"]["calibrated"][car]
    model = load_model(out / "models" / "calibrated_setting" / f"{car}.pt")
    assert isinstance(model, SettingLawModel) and model.sources["long"] == "fallback"
    # personalized_setting: its file the GP and the laws per setting
    assert set(metrics["rmse"]["personalized_setting"]) == set(metrics["rmse"]["personalized"])
    assert "personalized_setting" in metrics["recorded"]
    gp = load_model(out / "models" / "personalized_setting" / f"{car}.pt")
    assert isinstance(gp, SettingGPModel) and gp.laws.sources == model.sources
    assert metrics["setting_gp"] == {"base": "personalized", "frame": True, "frame_folds": {}}  # no fold: the frame
    report = (out / "report.md").read_text()
    assert "## The law per headway setting (`calibrated_setting`)" in report
    assert "Transfer cases" in report
    assert f"**ω = {rec['omega']:g}** (m/s)²" in report.split("## The law per headway setting")[1]
    assert "reads the gap in the setting's frame (gap/λ_s, where the law of s is the reference law): **yes**" in report
