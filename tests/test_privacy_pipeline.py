"""``make train`` with ``[federated] dp`` and ``privacy_sweep`` on the smoke config (real SUMO data, 3 rounds)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from federated.federation import accountant
from federated.pipelines.train import train_main
from federated.records import rounded
from federated.report import privacy_sections
from federated.report.results import ExperimentResults

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "scenarios" / "smoke" / "smoke.toml"
PRIVATE = """
[federated]
rounds = 3
dp = {clip = 0.5, noise_multiplier = 2.0}
privacy_sweep = {noise_multipliers = [1.0, 4.0], repeats = 2, methods = ["federated_mean", "personalized_mean"]}
"""


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dp_pipeline")
    cfg = root / "config" / "smoke.toml"
    cfg.parent.mkdir()
    cfg.write_text(SMOKE.read_text() + PRIVATE)
    env = {**os.environ, "DRIVEFED_RESULTS": str(root / "results")}
    proc = subprocess.run([sys.executable, "-m", "sim", "generate", str(cfg)], cwd=REPO, capture_output=True,
                          text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    old = os.environ.get("DRIVEFED_RESULTS")
    os.environ["DRIVEFED_RESULTS"] = env["DRIVEFED_RESULTS"]
    try:
        assert train_main([cfg]) == 0
    finally:
        os.environ.pop("DRIVEFED_RESULTS") if old is None else os.environ.__setitem__("DRIVEFED_RESULTS", old)
    return root / "results" / "smoke"


def test_metrics_record_the_guarantee_epsilon_and_the_sweep(trained):
    metrics = json.loads((trained / "metrics.json").read_text())
    privacy = metrics["privacy"]
    assert "vehicle-level" in privacy["guarantee"] and "RDP" in privacy["accountant"]
    assert privacy["dp"]["epsilon"] == rounded(accountant.epsilon_rdp(2.0, 3, 1e-5))
    assert privacy["dp"]["noise_std"] == rounded(2.0 * 0.5 / 2)  # z·C/n, two vehicles
    assert metrics["settings"]["federated"]["dp"] == {"clip": 0.5, "noise_multiplier": 2.0, "delta": 1e-5, "noise_seed": None}
    sweep = privacy["sweep"]
    assert [lv["noise_multiplier"] for lv in sweep["levels"]] == [1.0, 4.0]
    assert [lv["epsilon"] for lv in sweep["levels"]] == [rounded(accountant.epsilon_rdp(z, 3, 1e-5)) for z in (1.0, 4.0)]
    norms = sweep["update_norms"]["federated_mean"]
    assert sweep["clip"]["federated_mean"] == norms["median"] and norms["p10"] <= norms["median"] <= norms["max"]
    for level in sweep["levels"]:
        for method in ("federated_mean", "personalized_mean"):
            for vehicle, per in level["rmse_runs"][method].items():
                runs = per["brake"] if "brake" in per else next(iter(per.values()))
                assert len(runs) == 2 and np.all(np.isfinite(runs))
    # the sweep's non-private run is the ordinary one, when the main run is private it still is
    assert set(sweep["non_private"]) == {"federated_mean", "personalized_mean"}


def test_report_has_the_privacy_section(trained):
    text = (trained / "report.md").read_text()
    assert "## Differential privacy" in text and "| z | ε (RDP) | ε (exact) |" in text
    assert f"(ε, δ) = ({json.loads((trained / 'metrics.json').read_text())['privacy']['dp']['epsilon']:.3g}, 1e-05)" in text
    assert privacy_sections.section_privacy(ExperimentResults(trained)).startswith("## Differential privacy")
