"""The personalized-FL baselines on Flower (real Flower processes): one training of the smoke experiment with
RUNNER=flower covers a server-side optimiser (FedAdam: its state in the ServerApp), personal models in the
nodes' own context.state (APFL: the personal GP and α kept between rounds, the mixture sent back from the
node) and IFCA's k-cluster record; every round's loss, θ̂, each vehicle's clusters and the personalized
models' scores equal the in-process run's. Each method is a Flower run of its own (~30 s of start-up), so
the suite runs these three; ``DRIVEFED_FLOWER_ALL_BASELINES=1`` runs every algorithm."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO, SMOKE

ALL = ["fedprox", "fedavgm", "fedadam", "fedyogi", "ditto", "pfedme", "perfedavg", "apfl", "ifca_mean"]
METHODS = ALL if os.environ.get("DRIVEFED_FLOWER_ALL_BASELINES") else ["fedadam", "apfl", "ifca_mean"]
TABLES = f"""
[model]
preset = "dynamic"
methods = {json.dumps(METHODS)}
cond_cap = 64

[federated]
rounds = 3
local_steps = 4
"""


def train(root, runner: str):
    env = {**os.environ, "DRIVEFED_RESULTS": str(root / "results")}
    done = subprocess.run([sys.executable, "-m", "federated", "train", str(root / "smoke.toml"), "--runner", runner],
                          cwd=REPO, capture_output=True, text=True, timeout=1500, env=env)
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads((root / "results" / "smoke" / "metrics.json").read_text())


@pytest.mark.slow
def test_every_kind_of_baseline_on_flower_equals_in_process(tmp_path, smoke_data):
    runs = {}
    for runner in ("inprocess", "flower"):
        root = tmp_path / runner
        shutil.copytree(smoke_data / "smoke" / "data", root / "results" / "smoke" / "data")
        (root / "smoke.toml").write_text(SMOKE.read_text() + TABLES)
        runs[runner] = train(root, runner)
    here, there = runs["inprocess"], runs["flower"]
    for method in METHODS:
        a, b = here["rounds"][method], there["rounds"][method]
        assert len(a) == len(b) == 3
        np.testing.assert_allclose([r["global_loss"] for r in b], [r["global_loss"] for r in a], rtol=1e-12)
        assert [r.get("details") for r in b] == [r.get("details") for r in a]
        for name, value in here["global_params"][method].items():
            np.testing.assert_allclose(there["global_params"][method][name], value, rtol=1e-12)
        for vehicle, per_test in here["rmse"][method].items():
            for test, value in per_test.items():
                np.testing.assert_allclose(there["rmse"][method][vehicle][test], value, rtol=1e-12)
    assert set(here["rounds"]["ifca_mean"][-1]["details"]["clusters"]) == {"a1", "p1"}
