"""The privacy sweep of a recorded experiment (tests/data/openacc/recorded_smoke.toml's tiny sweep).

In process on the OpenACC excerpts: every car's physics-mean GP federated under DP-FedAvg,
each private model's residual scale c_r chosen again from that model and the car's own
training files, scored on the 60 s windows of the held-out file.
"""
from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from federated.config import load_setup
from federated.data import load_experiment
from federated.federation import accountant
from federated.model.families.gp import choose_scales
from federated.pipelines.methods import TrainOutcome, Trainer
from federated.model.selection import residual_scale
from federated.pipelines import recorded
from federated.pipelines.privacy_sweep import run_sweep
from federated.records import rounded
from sim.config.experiment import ConfigError

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "tests" / "data" / "openacc" / "recorded_smoke.toml"


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """(setup, data, build, score, captured θ̂ list, records of two sweeps, the ordinary run's rmse and c_r)."""
    root = tmp_path_factory.mktemp("dp_recorded")
    env = {**os.environ, "DRIVEFED_RESULTS": str(root)}
    proc = subprocess.run([sys.executable, "-m", "sim", "generate", str(CONFIG)], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    old = os.environ.get("DRIVEFED_RESULTS")
    os.environ["DRIVEFED_RESULTS"] = str(root)
    try:
        setup = load_setup(CONFIG)
        data = load_experiment(setup.data_dir, setup.experiment.name)
    finally:
        os.environ.pop("DRIVEFED_RESULTS") if old is None else os.environ.__setitem__("DRIVEFED_RESULTS", old)
    laws = recorded.calibrate_cars(setup, data)
    trainer = Trainer(setup, data, laws)
    score = recorded.private_scores(setup, data)
    seen: list[dict] = []  # every scored call: {method: {car: model}} before c_r is chosen

    def capturing(models):
        seen.append(models)
        return score(models)

    first = rounded(run_sweep(setup, len(data.vehicles), trainer, capturing))
    calls = list(seen)
    # a second run of the z = 20 level alone (cheaper): the same clip, the same noise seeds
    fed = setup.fed
    one = replace(setup, fed=replace(fed, privacy_sweep=replace(fed.privacy_sweep, noise_multipliers=(20.0,))))
    second = rounded(run_sweep(one, len(data.vehicles), Trainer(one, data, laws), score))
    # the ordinary run of the same methods: the train loop, c_r on training files, the headline rmse
    outcome = Trainer(setup, data, laws).run(TrainOutcome(), ["federated", "personalized"])
    models = {m: outcome.models[m] for m in ("federated", "personalized")}
    scales, _ = choose_scales(models, data, setup.prior)
    rmse, _, _ = recorded.evaluate_recorded(models, data)
    return {"setup": setup, "data": data, "calls": calls, "first": first, "second": second,
            "rmse": rounded(rmse), "scales": rounded(scales), "global": outcome.global_params["federated"]}


def test_epsilon_and_noise_std_are_the_accountants(smoke):
    sweep, setup = smoke["first"], smoke["setup"]
    rounds = setup.fed.rounds
    assert sweep["rounds"] == rounds and sweep["fleet_size"] == len(smoke["data"].vehicles)
    assert [lv["noise_multiplier"] for lv in sweep["levels"]] == [0.5, 20.0]
    for lv in sweep["levels"]:
        z = lv["noise_multiplier"]
        assert lv["epsilon"] == rounded(accountant.epsilon_rdp(z, rounds, 1e-5))
        assert lv["epsilon_exact"] == rounded(accountant.epsilon_exact(z, rounds, 1e-5))
        assert lv["noise_std"]["federated"] == rounded(z * sweep["clip"]["federated"] / sweep["fleet_size"])
    assert sweep["levels"][0]["epsilon"] > 10 > 1 > sweep["levels"][1]["epsilon"]


def test_non_private_entry_is_the_ordinary_run(smoke):
    sweep = smoke["first"]
    assert sweep["non_private"] == smoke["rmse"]  # same θ̂, same c_r rule, same 60 s window RMSE
    assert sweep["non_private_chosen"] == smoke["scales"]
    assert set(sweep["non_private"]) == {"federated", "personalized"}


def test_noise_seeds_are_deterministic(smoke):
    first, second = smoke["first"], smoke["second"]
    assert second["levels"] == first["levels"][1:]
    assert (second["clip"], second["non_private"], second["non_private_chosen"]) == (
        first["clip"], first["non_private"], first["non_private_chosen"])
    runs = smoke["first"]["levels"][0]["rmse_runs"]["personalized"]
    per_seed = next(iter(next(iter(runs.values())).values()))
    assert len(per_seed) == 2 and per_seed[0] != per_seed[1]  # the two noise seeds differ


def test_larger_noise_moves_theta_more(smoke):
    # calls: non-private, then z = 0.5 (2 seeds), then z = 20 (2 seeds); federated models carry θ̂
    calls = smoke["calls"]
    assert len(calls) == 5

    def shift(models):
        model = next(iter(models["federated"].values()))
        got = model.get_shared()
        return float(np.sqrt(sum(np.sum((np.asarray(got[k]) - np.asarray(smoke["global"][k])) ** 2) for k in got)))

    assert shift(calls[0]) < 1e-9  # the sweep's non-private run is the ordinary θ̂
    small, large = [shift(c) for c in calls[1:3]], [shift(c) for c in calls[3:5]]
    assert max(small) < min(large)


def test_private_residual_scale_is_chosen_from_the_private_model(smoke):
    setup, data = smoke["setup"], smoke["data"]
    level = smoke["first"]["levels"][1]  # z = 20: θ̂ far from the non-private one
    models = smoke["calls"][3]["personalized"]
    table = {car: residual_scale.scale_table(m, data.vehicles[car], data.step_length, setup.prior.residual_scales)
             for car, m in models.items()}
    assert level["chosen"]["personalized"][0] == rounded(residual_scale.choose(table, "per_car"))
    # and not the non-private choice copied: at this noise some car's c_r differs (seed 0 or 1)
    assert any(run != smoke["scales"]["personalized"] for run in level["chosen"]["personalized"])


def _config_text() -> str:
    """The smoke recorded config with its data paths made absolute (to be written elsewhere)."""
    return CONFIG.read_text().replace('"mixed_dynamic', f'"{CONFIG.parent}/mixed_dynamic').replace(
        '"short_setting', f'"{CONFIG.parent}/short_setting')


def test_fleet_residual_scale_is_refused_under_dp(tmp_path):
    text = _config_text()
    path = tmp_path / "rec.toml"
    path.write_text(text.replace('residual_scale = "per_car"', 'residual_scale = "fleet"'))
    with pytest.raises(ConfigError, match=r"rec\.toml: federated\.privacy_sweep: model\.residual_scale = \"fleet\""):
        load_setup(path)
    path.write_text(text.replace('residual_scale = "per_car"', 'residual_scale = "fleet"').replace(
        "privacy_sweep =", "dp = {clip = 0.5, noise_multiplier = 1.0}\nprivacy_sweep ="))
    with pytest.raises(ConfigError, match=r"rec\.toml: federated\.dp: model\.residual_scale"):
        load_setup(path)
    path.write_text(text.replace('residual_scale = "per_car"', "residual_scale = 0.5"))
    assert load_setup(path).fed.privacy_sweep.noise_multipliers == (0.5, 20.0)  # a fixed c_r is fine


def test_fleet_law_is_refused_under_dp(tmp_path):
    """federated_calibrated publishes the averaged laws without noise: not with [federated] dp (a
    privacy_sweep only tabulates the swept methods, so there it may stay)."""
    text = _config_text()
    text = text.replace('residual_scale = "per_car"', 'residual_scale = "per_car"\nfleet_law = true')
    path = tmp_path / "rec.toml"
    path.write_text(text)
    assert load_setup(path).prior.fleet_law  # with a sweep only: allowed
    path.write_text(text.replace("privacy_sweep =", "dp = {clip = 0.5, noise_multiplier = 1.0}\nprivacy_sweep ="))
    with pytest.raises(ConfigError, match=r"rec\.toml: federated\.dp: model\.fleet_law = true shares"):
        load_setup(path)
    path.write_text(text.replace("fleet_law = true", "fleet_law = false").replace(
        "privacy_sweep =", "dp = {clip = 0.5, noise_multiplier = 1.0}\nprivacy_sweep ="))
    assert load_setup(path).fed.dp.noise_multiplier == 1.0
