"""DP-FedAvg on Flower (simulation engine) gives the in-process per-round parameters, noise included."""
from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("flwr")

import federated.federation.flower.runner as flower_runner  # noqa: E402
from federated.config import load_setup  # noqa: E402
from federated.data import load_experiment  # noqa: E402
from federated.federation.builders import client_settings, make_strategy, make_template, vehicle_arrays  # noqa: E402
from federated.federation.client import VehicleClient  # noqa: E402
from federated.federation.flower.processes import pids_with_env  # noqa: E402
from federated.federation.inprocess import run_inprocess  # noqa: E402
from federated.federation.privacy import DPFedAvg  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "scenarios" / "smoke" / "smoke.toml"
ROUNDS = 3
TOL = 1e-12


@pytest.fixture(scope="module")
def private_smoke(smoke_data, tmp_path_factory) -> tuple[Path, Path]:
    """The smoke config with ``[federated] dp`` on, and a results root whose ``smoke/data`` are the session's
    smoke datasets (``[federated]`` is no part of the simulation: the same data)."""
    root = tmp_path_factory.mktemp("dp_flower")
    cfg = root / "config" / "smoke.toml"
    cfg.parent.mkdir()
    cfg.write_text(SMOKE.read_text() + "\n[federated]\ndp = {clip = 0.2, noise_multiplier = 1.5, noise_seed = 4}\n")
    results = root / "results"
    (results / "smoke").mkdir(parents=True)
    os.symlink(smoke_data / "smoke" / "data", results / "smoke" / "data")
    return cfg, results


def test_dp_flower_equals_inprocess_per_round(private_smoke, tmp_path, monkeypatch):
    cfg, results = private_smoke
    monkeypatch.setenv("DRIVEFED_RESULTS", str(results))
    torch.set_num_threads(1)
    setup = load_setup(cfg)
    data = load_experiment(setup.data_dir, setup.experiment.name)
    template = make_template(setup, "linear")
    clients = [VehicleClient(v, template, *vehicle_arrays(setup.features, vd), client_settings(setup.fed))
               for v, vd in data.vehicles.items()]
    strategy = make_strategy(template, setup.fed, len(clients))
    assert isinstance(strategy, DPFedAvg)
    seen = []
    run_inprocess(clients, template.get_shared(), strategy, ROUNDS, progress=False, on_round=lambda r, p: seen.append(p))
    plain = []
    run_inprocess(clients, template.get_shared(), make_strategy(template, replace(setup.fed, dp=None)), ROUNDS, progress=False,
                  on_round=lambda r, p: plain.append(p))
    work = tmp_path / "work"
    result = flower_runner.run_flower(clients, template.get_shared(), make_strategy(template, setup.fed, len(clients)),
                                      ROUNDS, round_timeout=120, progress=False, setup=setup, mean="linear",
                                      work_dir=work, personalize=False)
    assert not pids_with_env(f"FLWR_HOME={work / 'flwr-home'}")
    assert len(result.round_params) == ROUNDS
    for r in range(ROUNDS):
        for name in seen[r]:
            np.testing.assert_allclose(result.round_params[r][name], seen[r][name], rtol=0, atol=TOL, err_msg=f"{r} {name}")
    # the noise is there: the private run is not the plain one
    assert max(np.abs(seen[0][k] - plain[0][k]).max() for k in seen[0]) > 1e-3
