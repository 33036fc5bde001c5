"""Every registered model family through the same checks (federated.pipelines.conformance): fit, its model
file, prediction, an open-loop rollout and a SUMO replay (real SUMO), on the smoke configs; and the door's
own rules (registry names, options, a family that cannot run refused at load)."""
from __future__ import annotations

import shutil

import pytest

from conftest import REPO, SMOKE
from federated import registry
from federated.config import load_setup
from federated.data import load_experiment
from federated.pipelines.conformance import ConformanceError, check_methods

OPENACC = REPO / "tests" / "data" / "openacc"
DYNAMIC = """
[model]
preset = "dynamic"
methods = {methods}
cond_cap = 32

[federated]
rounds = 2
local_steps = 3
personalization_steps = 3
"""
RECORDED = f"""\
seed = 3
step_length = 0.1

[recorded]
format = "openacc"
train = ["{OPENACC / 'short_setting_dynamic_part26_excerpt.csv.gz'}"]
test = ["{OPENACC / 'mixed_dynamic_part7_excerpt.csv.gz'}"]

[model]
preset = "dynamic"
inputs = ["gap", "dv", "speed", "leader_accel", "accel"]
methods = ["federated", "personalized"]
cond_cap = 32
residual_scales = [0.0, 0.5]
calibration_starts = 1
fleet_law = true
setting_law = true

[federated]
rounds = 1
local_steps = 2
batch_size = 32
personalization_steps = 2
"""

# family → (which experiment, the methods trained, the methods checked)
CASES = {
    "gp": ("simulated", ["local", "pooled", "federated", "personalized", "fedprox"], None),
    "idm": ("simulated", ["idm", "federated_idm", "personalized_idm"], None),
    "law": ("recorded", ["calibrated", "federated_calibrated", "personalized_calibrated"], None),
    "setting_law": ("recorded", ["calibrated", "federated", "personalized", "calibrated_setting"],
                    ["calibrated_setting"]),
    "setting_gp": ("recorded", ["calibrated", "federated", "personalized", "calibrated_setting", "personalized_setting"],
                   ["personalized", "personalized_setting"]),
}


def test_every_registered_family_has_a_conformance_case():
    assert set(CASES) == set(registry.names("family"))


@pytest.fixture(scope="module")
def simulated(tmp_path_factory, smoke_data):
    root = tmp_path_factory.mktemp("families_smoke")
    shutil.copytree(smoke_data / "smoke" / "data", root / "smoke" / "data")
    return root


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    import subprocess
    import sys

    root = tmp_path_factory.mktemp("families_recorded")
    (root / "rec.toml").write_text(RECORDED)
    done = subprocess.run([sys.executable, "-m", "sim", "generate", str(root / "rec.toml")], cwd=REPO,
                          capture_output=True, text=True, timeout=300,
                          env={**__import__("os").environ, "DRIVEFED_RESULTS": str(root / "results")})
    assert done.returncode == 0, done.stderr[-2000:]
    return root


@pytest.mark.parametrize("family", sorted(CASES))
def test_a_family_conforms(family, simulated, recorded, monkeypatch, tmp_path):
    kind, methods, checked = CASES[family]
    if kind == "simulated":
        config = tmp_path / "smoke.toml"
        config.write_text(SMOKE.read_text() + DYNAMIC.format(methods=str(methods).replace("'", '"')))
        monkeypatch.setenv("DRIVEFED_RESULTS", str(simulated))
        laws = None
    else:
        config = recorded / "rec.toml"
        monkeypatch.setenv("DRIVEFED_RESULTS", str(recorded / "results"))
    setup = load_setup(config)
    data = load_experiment(setup.data_dir, setup.experiment.name)
    if kind == "recorded":
        from federated.pipelines.recorded import calibrate_cars

        laws = calibrate_cars(setup, data)
    outcome = check_methods(setup, data, methods, laws, checked)
    for method in checked or methods:
        assert setup.method(method).family == family or method in ("calibrated", "personalized")
        assert set(outcome.models[method]) == set(data.vehicles)


def test_a_model_that_predicts_nan_fails_the_check(simulated, monkeypatch, tmp_path):
    """The checks can fail: a family whose models predict NaN is named with its method, vehicle and check."""
    from federated.model.families.gp import GPFamily

    config = tmp_path / "smoke.toml"
    config.write_text(SMOKE.read_text() + DYNAMIC.format(methods='["local"]'))
    monkeypatch.setenv("DRIVEFED_RESULTS", str(simulated))
    setup = load_setup(config)
    data = load_experiment(setup.data_dir, setup.experiment.name)
    template = GPFamily.template

    def broken(self, vehicle, data, step_length, law=None):
        model = template(self, vehicle, data, step_length, law)
        model.predict_dist = lambda x, noise=True: (x[:, 0] * float("nan"), x[:, 0] * 0.0)
        return model

    monkeypatch.setattr(GPFamily, "template", broken)
    with pytest.raises(ConformanceError, match=r"method 'local', vehicle 'a1': predict: a non-finite mean"):
        check_methods(setup, data, ["local"])


def test_a_family_that_cannot_run_is_refused_at_load_naming_the_method(tmp_path):
    """The calibrated law needs recorded cars: on a simulated experiment the config is refused, one line."""
    import subprocess
    import sys

    config = tmp_path / "smoke.toml"
    config.write_text(SMOKE.read_text() + DYNAMIC.format(methods='["local", "federated_calibrated"]'))
    done = subprocess.run([sys.executable, "-m", "federated", "train", str(config)], cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 2
    assert done.stderr.count("error:") == 1
    assert "model.methods: 'federated_calibrated' (law) cannot run here" in done.stderr


def test_the_library_fits_and_federates_by_registry_name():
    """federated.fit / federate take a family and a strategy by name; a family that fits on trajectories, an
    unknown name or a bad option is an ArgumentError naming the argument."""
    import numpy as np

    import federated
    from sim.config.arguments import ArgumentError

    rng = np.random.default_rng(1)
    x = np.column_stack([rng.uniform(5, 40, 80), rng.normal(0, 1, 80), rng.uniform(5, 20, 80), rng.normal(0, 0.3, 80)])
    y = 0.05 * (x[:, 0] - 20) + 0.4 * x[:, 1]
    settings = federated.FederatedConfig(rounds=2, local_steps=3, batch_size=16, personalization_steps=2)
    plain = federated.fit(x, y, settings=settings)
    named = federated.fit(x, y, family="gp", options={"mean": "zero"}, settings=settings)
    for k, v in plain.get_shared().items():
        np.testing.assert_array_equal(v, named.get_shared()[k])  # the same code path, run twice
    data = {"a": (x[:40], y[:40]), "b": (x[40:], y[40:])}
    fedavg = federated.federate(data, settings=settings, personalize=False)
    prox = federated.federate(data, settings=settings, personalize=False, strategy="fedprox", strategy_options={"mu": 0.0})
    for k in fedavg.params:
        np.testing.assert_allclose(prox.params[k], fedavg.params[k], rtol=1e-12, atol=0)  # μ = 0: FedAvg's steps
    strong = federated.federate(data, settings=settings, personalize=False, strategy="fedprox",
                                strategy_options={"mu": 50.0})
    assert any(not np.allclose(fedavg.params[k], strong.params[k]) for k in fedavg.params)
    for call, argument in [(lambda: federated.fit(x, y, family="nope"), "family"),
                           (lambda: federated.fit(x, y, family="idm"), "family"),
                           (lambda: federated.fit(x, y, options={"mean": "cubic"}), "options"),
                           (lambda: federated.federate(data, strategy="nope"), "strategy"),
                           (lambda: federated.federate(data, strategy="fedprox", strategy_options={"mu": -1}),
                            "strategy_options")]:
        with pytest.raises(ArgumentError) as caught:
            call()
        assert caught.value.argument == argument, caught.value
