"""Fair tuning (federated.pipelines.tuning): a strategy option set to "folds" is chosen from the strategy's stated
grid on training folds only — every value's fold scores recorded, the lowest mean chosen, the test data never
read — and the method then trains once with it."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import SMOKE
from federated.config import load_setup
from federated.data import load_experiment
from federated.pipelines import tuning
from federated.pipelines.methods import TrainOutcome, Trainer

TABLES = """
[model]
preset = "dynamic"
methods = ["ditto"]
cond_cap = 32

[federated]
rounds = 2
local_steps = 3

[methods.ditto]
lam = "folds"
"""


@pytest.fixture(scope="module")
def trained(smoke_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("tuning")
    config = root / "smoke.toml"
    config.write_text(SMOKE.read_text() + TABLES)
    setup = load_setup(config)
    data = load_experiment(smoke_data / "smoke" / "data", "smoke")
    outcome = TrainOutcome()
    models = Trainer(setup, data).train(setup.method("ditto"), outcome)
    return setup, data, outcome, models


def test_every_value_of_the_grid_is_scored_on_each_fold_and_the_lowest_mean_chosen(trained):
    setup, _, outcome, models = trained
    record = outcome.records["tuning"]["ditto"]["lam"]
    assert record["grid"] == [0.01, 0.1, 1.0]
    assert set(record["fold_scores"]) == {"0.01", "0.1", "1"}
    assert all(len(s) == tuning.PARTS and all(np.isfinite(s)) for s in record["fold_scores"].values())
    means = [np.mean(record["fold_scores"][f"{v:g}"]) for v in record["grid"]]
    assert record["chosen"] == record["grid"][int(np.argmin(means))]
    assert set(models) == {"a1", "p1"}


def test_the_folds_hold_out_training_recordings_only(trained):
    _, data, _, _ = trained
    for fold in range(tuning.PARTS):
        part, held = tuning.fold_data(data, fold)
        for vehicle, vd in part.vehicles.items():
            assert not vd.test  # no test trajectory reaches a fold
            rows = sum(t.rows for t in vd.train.values()) + sum(t.rows for t in held[vehicle])
            assert rows == sum(t.rows for t in data.vehicles[vehicle].train.values())


def test_the_choice_does_not_read_the_test_data(trained):
    setup, data, outcome, _ = trained
    blind = dataclasses.replace(data, vehicles={v: dataclasses.replace(vd, test={}) for v, vd in data.vehicles.items()})
    _, record = tuning.choose(Trainer(setup, blind), setup.method("ditto"))
    want = outcome.records["tuning"]["ditto"]["lam"]["fold_scores"]
    for value, scores in record["lam"]["fold_scores"].items():
        np.testing.assert_allclose(scores, want[value], rtol=1e-12)
