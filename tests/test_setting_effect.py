"""What a headway setting scales in the law: the whole desired distance or the time gap only
(sim.recorded.calibration.SETTING_EFFECTS), and the training-fold study that chooses between them
(studies.setting_effect). Synthetic cars of tests/test_setting_law.py, driven by known laws."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim.recorded.calibration import scaled_theta
from tests.numerics import assert_close

from federated.data import VehicleData
from federated.model.kinds import setting_law
from federated.model.kinds.setting_gp import SettingGPModel
from studies import setting_effect
from test_setting_law import DT, TRUE, drive, laws_of


def test_each_effect_scales_its_part_of_the_desired_distance():
    th = np.array(TRUE["A"])
    assert_close(scaled_theta(th, np.log(2.0)), th * [1, 1, 1, 2, 2, 1])
    assert_close(scaled_theta(th, np.log(2.0), "time_gap"), th * [1, 1, 1, 2, 1, 1])
    with pytest.raises(ValueError, match="'headway': known distance, time_gap"):
        scaled_theta(th, 0.0, "headway")


GAP_LONG = np.log(1.7)  # one time-gap ratio of the long setting for every car, as one ACC's settings


def time_gap_fleet() -> dict[str, VehicleData]:
    """The cars of test_setting_law.fleet, but their long setting lengthens the time gap only
    (d* = λ·v·τ* + δ*, δ* ≥ 2 m), by one ratio for all: C never drives it in training."""
    out = {}
    for i, car in enumerate(sorted(TRUE)):
        th = np.array(TRUE[car])
        train = {f"short{k}": drive(th, 10 * i + k, "short", car, f"short{k}") for k in range(2)}
        if car != "C":
            train["long0"] = drive(scaled_theta(th, GAP_LONG, "time_gap"), 10 * i + 5, "long", car, "long0")
        out[car] = VehicleData(car, "recorded", train, {})
    return out


@pytest.fixture(scope="module")
def study():
    vehicles = time_gap_fleet()
    return vehicles, setting_effect.compare(vehicles, laws_of(vehicles), DT)


def test_the_time_gap_law_recovers_a_time_gap_setting_and_the_study_prefers_it(study):
    vehicles, result = study
    c = result["candidates"]
    assert result["preferred"] == "time_gap"
    for kind in ("own_setting", "held_out_setting"):
        assert c["time_gap"][kind]["median"]["speed_rmse"] < c["distance"][kind]["median"]["speed_rmse"]
    assert set(c["time_gap"]["held_out_setting"]["folds"]) == {"A/long", "B/long"}
    assert set(c["time_gap"]["own_setting"]["folds"]) == {f"{car}/short{k}" for car in TRUE for k in range(2)}
    assert c["calibrated"]["own_setting"]["median"]["folds"] == 6
    assert c["time_gap"]["fleet_log_scales"]["long"] == pytest.approx(GAP_LONG, abs=0.03)
    fitted = setting_law.setting_laws(vehicles, laws_of(vehicles), DT, effect="time_gap")
    for car in ("A", "B"):
        m = fitted.models[car]
        assert m.log_scales["long"] == pytest.approx(GAP_LONG, abs=0.03)
        assert_close(m.class_for("long").tau, m.theta[3] * np.exp(m.log_scales["long"]))
        assert_close(m.class_for("long").delta, m.theta[4])  # δ* is not scaled
    back = setting_law.SettingLawModel.from_payload(fitted.models["C"].to_payload())
    assert back.effect == "time_gap"
    payload = fitted.models["C"].to_payload()
    del payload["effect"]  # a file written before the effect was recorded: the whole distance
    assert setting_law.SettingLawModel.from_payload(payload).effect == "distance"
    with pytest.raises(ValueError, match="frame needs laws whose setting scales the whole desired distance"):
        SettingGPModel(type("GP", (), {"law_prior": object()})(), fitted.models["C"], frame=True)


def test_the_table_names_every_candidate_and_the_decision(study):
    _, result = study
    text = setting_effect.format_table(result)
    for name in ("distance", "time_gap", "calibrated", "preferred: time_gap"):
        assert name in text


def test_a_study_of_an_untrained_experiment_is_one_error_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DRIVEFED_RESULTS", str(tmp_path / "results"))
    excerpt = Path(__file__).parent / "data" / "openacc" / "mixed_dynamic_part7_excerpt.csv.gz"
    config = tmp_path / "rec.toml"  # valid, never imported nor trained
    config.write_text(f'seed = 1\nstep_length = 0.1\n[recorded]\nformat = "openacc"\ntrain = ["{excerpt}"]\n'
                      '[model]\npreset = "dynamic"\n')
    assert setting_effect.main([str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "manifest" in err[0] and "make scenarios" in err[0]
    assert setting_effect.main([]) == 2 and "usage: python -m studies.setting_effect CONFIG" in capsys.readouterr().err
