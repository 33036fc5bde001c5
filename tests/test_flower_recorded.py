"""A ``[recorded]`` experiment on Flower equals it in-process: every node fits its own car's Eq. 1-2
law on its own training files (``builders.make_client``), trains the GP on that law's residual and
personalizes it there; only the residual GP's shared record travels, through DP-FedAvg.

The OpenACC excerpts of tests/data/openacc (recorded_smoke.toml without its privacy sweep, its
linear-mean methods: one Flower run; test_flower_runs runs the zero mean's; with ``[federated] dp``,
so the Gaussian noise and the clipping are compared too), trained by ``python -m federated train``
in-process (a subprocess) and with ``runner="flower"`` (Flower's simulation engine, real processes)
side by side.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from federated.federation.inprocess import run_inprocess
from federated.federation.privacy import DPFedAvg
from federated.federation.strategies.fedavg import FedAvg
from test_flower_runs import assert_params_close, rounds_match_inprocess, train_both_runners

REPO = Path(__file__).resolve().parents[1]
SOURCE = REPO / "tests" / "data" / "openacc" / "recorded_smoke.toml"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(metrics.json text by runner, the recorded Flower calls)."""
    root = tmp_path_factory.mktemp("flower_recorded")
    text = SOURCE.read_text()
    text = re.sub(r"^privacy_sweep = .*$", "", text, flags=re.M)  # its retraining is not what is compared here
    # the linear-mean family on Flower here (the zero mean's run is test_flower_runs'): one Flower run, not two
    text = re.sub(r"^methods = .*$", 'methods = ["local", "pooled", "federated_mean", "personalized_mean"]', text,
                  count=1, flags=re.M)
    # DP-FedAvg (clip 0.2 in the shared parameters' units, z = 1.5): every round's noise from (noise_seed, round)
    text = text.replace("[federated]\n", "[federated]\ndp = {clip = 0.2, noise_multiplier = 1.5, noise_seed = 4}\n", 1)
    for name in re.findall(r'"(\w+_excerpt\.csv\.gz)"', text):  # the excerpts, where the config now lives
        text = text.replace(f'"{name}"', f'"{SOURCE.parent / name}"')
    config = root / "recorded_flower.toml"
    config.write_text(text)
    roots = {runner: root / runner for runner in ("inprocess", "flower")}
    proc = subprocess.run([sys.executable, "-m", "sim", "generate", str(config)], cwd=REPO,
                          env={**os.environ, "DRIVEFED_RESULTS": str(roots["inprocess"])},
                          capture_output=True, text=True, timeout=900)  # a cap: seconds idle
    assert proc.returncode == 0, proc.stderr[-2000:]
    (roots["flower"] / config.stem).mkdir(parents=True)
    os.symlink(roots["inprocess"] / config.stem / "data", roots["flower"] / config.stem / "data")
    return train_both_runners(config, roots, tmp_path_factory)


def test_recorded_train_on_flower_reproduces_the_inprocess_metrics(trained):
    metrics, calls = trained
    assert [c["method"] for c in calls] == ["federated_mean"]  # federated_mean ran on Flower, once
    inprocess, on_flower = json.loads(metrics["inprocess"]), json.loads(metrics["flower"])
    assert inprocess["settings"]["federated"].pop("runner") == "inprocess"
    assert on_flower["settings"]["federated"].pop("runner") == "flower"
    assert on_flower == inprocess  # every score, θ̂, c_r, round record (metrics.json keeps 6 digits)


def test_recorded_rounds_and_personalization_match_inprocess_on_every_node(trained):
    _, calls = trained
    for call in calls:
        assert all(c.model.kind == "gp_physics" and c.model.law is not None for c in call["clients"])
        rounds_match_inprocess(call)
        result = call["result"]
        assert set(result.personalized) == {c.vehicle for c in call["clients"]}
        for client in call["clients"]:  # the node personalized the residual GP of its own law
            assert_params_close(client.personalize(result.params).get_shared(), result.personalized[client.vehicle])
        assert not np.array_equal(result.params["log_lengthscale"], call["initial"]["log_lengthscale"])


def test_the_private_rounds_on_flower_carry_the_noise(trained):
    """The comparison above is of private rounds: DP-FedAvg ran, and its θ̂ is not plain FedAvg's."""
    metrics, calls = trained
    (call,) = calls
    strategy = call["strategy"]
    assert isinstance(strategy, DPFedAvg) and strategy.mechanism.noise_std > 0
    plain = run_inprocess(call["clients"], call["initial"], FedAvg(call["initial"], strategy.bounds), call["rounds"],
                          progress=False)
    private = call["result"].params
    assert max(np.abs(private[k] - plain.params[k]).max() for k in private) > 1e-3
    assert json.loads(metrics["flower"])["privacy"]["dp"]["epsilon"] > 0
