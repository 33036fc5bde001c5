"""federated.model.kinds.setting_law: the Eq. 1-2 law per ACC headway setting, the fleet's scale for unseen settings.

Synthetic cars driven by known laws (sim.recorded.calibration's exact rollouts) so the fitted scales can be
checked against the truth; small and fast.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim.datasets.trace import COLUMNS, Trace, as_trace
from sim.recorded.calibration import PARAMS, params_of, rollout_windows, scaled_theta, to_space, vehicle_class
from tests.numerics import assert_close

from federated.data import VehicleData
from federated.model.kinds import setting_law
from federated.model.kinds.physics_model import PhysicsDriverModel
from federated.model.evaluation.recorded_scoring import score_files

DT = 0.1
TRUE = {"A": (0.08, 0.5, 0.0, 1.0, 3.0, 0.4), "B": (0.1, 0.6, 0.0, 0.9, 4.0, 0.5), "C": (0.06, 0.45, 0.0, 1.2, 2.0, 0.3)}
LONG = {"A": math.log(1.6), "B": math.log(1.8), "C": math.log(1.7)}


def drive(theta, seed: int, setting: str | None, car: str, stem: str, rows: int = 600) -> Trace:
    rng = np.random.default_rng(seed)
    t = np.arange(rows) * DT
    vl = 12 + 3 * np.sin(2 * np.pi * t / (30 + 10 * rng.random())) + 1.5 * np.sin(2 * np.pi * t / 11)
    al = np.append(np.diff(vl) / DT, 0.0)
    gap0 = theta[3] * vl[0] + theta[4]
    track = as_trace(dict(zip(COLUMNS, (vl, al, vl.copy(), np.zeros(rows), np.full(rows, gap0)))), step_length=DT)
    run = rollout_windows(vehicle_class(car, theta, True), [track], DT)[0]
    accel = np.append(np.diff(run.speed) / DT, 0.0)
    return Trace(car, stem, DT, t, vl, al, run.speed, accel, run.gap, 0, setting)


def fleet(test_long_for_c: bool = True) -> dict[str, VehicleData]:
    out = {}
    for i, car in enumerate(sorted(TRUE)):
        th = np.array(TRUE[car])
        train = {f"short{k}": drive(th, 10 * i + k, "short", car, f"short{k}") for k in range(2)}
        if car != "C":  # C never drives the long setting in training
            train["long0"] = drive(scaled_theta(th, LONG[car]), 10 * i + 5, "long", car, "long0")
        test = {"long9": drive(scaled_theta(th, LONG[car]), 10 * i + 9, "long", car, "long9")}
        out[car] = VehicleData(car, "recorded", train, test)
    return out


def laws_of(vehicles) -> dict[str, PhysicsDriverModel]:
    # a deliberately rough start (every car the same): the fit has to find each car's law
    return {c: PhysicsDriverModel(vehicle_class(c, (0.08, 0.5, 0.0, 1.0, 3.0, 0.4), True), DT) for c in vehicles}


@pytest.fixture(scope="module")
def fitted():
    vehicles = fleet()
    return vehicles, setting_law.setting_laws(vehicles, laws_of(vehicles), DT)


def test_resolve_sources():
    own, fl = {"short": 0.0, "long": 0.5}, {"short": 0.0, "long": 0.6}
    assert setting_law.resolve("long", own, fl) == (0.5, "own")
    assert setting_law.resolve("long", {"short": 0.0}, fl) == (0.6, "fleet")
    assert setting_law.resolve("long", {"short": 0.0}, fl, use_fleet=False) == (0.0, "reference")
    log, src = setting_law.resolve("medium", {"short": 0.0}, fl)
    assert src == "interpolated" and log == pytest.approx(0.3)
    assert setting_law.resolve(None, own, fl) == (None, "fallback")
    assert setting_law.resolve("medium", {"long": 0.5}, {"long": 0.5}) == (None, "fallback")  # one neighbour only


def test_own_fit_where_driven_fleet_offset_where_not(fitted):
    vehicles, got = fitted
    rec = got.record
    assert rec["reference"] == "short"
    for car in ("A", "B"):  # drove long: its own scale, close to the truth
        assert got.models[car].sources["long"] == "own"
        assert got.models[car].log_scales["long"] == pytest.approx(LONG[car], abs=0.03)
        assert_close(got.models[car].log_scales["long"], rec["cars"][car]["log_scales"]["long"])
    c = got.models["C"]
    assert c.sources["long"] == "fleet"
    w = {k: rec["cars"][k]["steps"]["long"] for k in ("A", "B")}
    fedavg = sum(w[k] * rec["cars"][k]["sent"]["log_scales"]["long"] for k in w) / sum(w.values())  # what they sent
    assert_close(c.log_scales["long"], fedavg)
    assert_close(rec["fleet_log_scales"]["long"], fedavg)
    assert c.sources["medium"] == "interpolated"
    assert_close(c.log_scales["medium"], fedavg / 2)
    assert rec["cars"]["C"]["train_settings"] == ["short"]
    assert rec["cars"]["C"]["test_files"] == {"long9": "long"}


def test_transfer_beats_the_reference_law_on_the_unseen_setting(fitted):
    vehicles, got = fitted
    c = got.models["C"]
    held = vehicles["C"].segments("test")
    scored = score_files(c, held, DT)["long9"][0]
    plain = score_files(c.for_setting("short"), held, DT)["long9"][0]
    assert scored["gap_rmse_windows"] < 0.5 * plain["gap_rmse_windows"]
    # an unknown setting drives the fallback (the car's calibrated law) exactly
    unknown = {"x": [dataclasses.replace(t, setting=None) for t in held["long9"]]}
    base = PhysicsDriverModel(c.vehicle_class, DT)
    assert_close(score_files(c, unknown, DT)["x"][0]["speed_rmse_windows"],
                 score_files(base, unknown, DT)["x"][0]["speed_rmse_windows"])


def test_test_files_change_nothing_chosen(fitted):
    vehicles, got = fitted
    other = {c: dataclasses.replace(vd, test={k: drive(np.array(TRUE["A"]) * 1.3, 99, t.setting, c, k)
                                              for k, t in vd.test.items()})
             for c, vd in vehicles.items()}
    again = setting_law.setting_laws(other, laws_of(other), DT)
    assert again.record["use_fleet_for_unseen"] == got.record["use_fleet_for_unseen"]
    for car in vehicles:
        assert_close(again.models[car].theta, got.models[car].theta)
        assert again.models[car].log_scales == got.models[car].log_scales
    assert again.record["transfer_folds"] == got.record["transfer_folds"]
    assert again.record["omega_folds"] == got.record["omega_folds"] and again.record["omega"] == got.record["omega"]


def _distance_to_fleet(theta, logs, rec) -> float:
    """‖φ − φ̄‖² + Σ_s (log λ_s − log λ̄_s)² over the fitted θ and the known settings (the pull's penalty / ω)."""
    free = [0, 1, 3, 4, 5]
    d = to_space(np.asarray(theta))[free] - to_space(np.array([rec["prior"][k] for k in PARAMS]))[free]
    return float(d @ d + sum((v - rec["fleet_log_scales"][g]) ** 2 for g, v in logs.items()
                             if g in rec["fleet_log_scales"]))


def test_the_pull_toward_the_fleet_is_chosen_on_training_folds_and_shrinks(fitted):
    vehicles, got = fitted
    rec = got.record
    assert rec["omega"] == setting_law.choose_omega({c: {float(w): v for w, v in t.items()}
                                                     for c, t in rec["omega_folds"].items()})
    assert set(rec["omega_folds"]) == set(vehicles)
    assert 0 < rec["omega"] < math.inf  # the synthetic folds choose a finite pull (their table, not a default)
    for car, cr in rec["cars"].items():  # the pulled law is nearer the fleet than the car's own fit
        assert _distance_to_fleet(cr["theta"], cr["log_scales"], rec) < _distance_to_fleet(
            cr["sent"]["theta"], cr["sent"]["log_scales"], rec)
        assert_close(got.models[car].theta, cr["theta"])


def test_a_heavy_pull_gives_the_fleet_law():
    vehicles = fleet()
    trajs = vehicles["A"].train_trajectories()
    start = np.array(TRUE["A"])
    own = setting_law.fit_car(trajs, DT, start, "short")
    prior, fleet_logs = np.array(TRUE["B"]), {"short": 0.0, "long": LONG["B"]}
    same = setting_law.fit_car(trajs, DT, start, "short", prior=prior, omega=0.0, fleet=fleet_logs)
    assert_close(same.theta, own.theta)
    heavy = setting_law.fit_car(trajs, DT, start, "short", prior=prior, omega=1e6, fleet=fleet_logs)
    assert_close(heavy.theta[[0, 1, 3, 4, 5]], prior[[0, 1, 3, 4, 5]], rtol=1e-3, atol=1e-4)
    assert heavy.log_scales["long"] == pytest.approx(LONG["B"], abs=1e-3)
    assert own.log_scales["long"] == pytest.approx(LONG["A"], abs=0.03)  # and without the pull, its own


def test_payload_round_trip(fitted):
    _, got = fitted
    m = got.models["C"]
    back = setting_law.SettingLawModel.from_payload(m.to_payload())
    assert back.log_scales == m.log_scales and back.sources == m.sources
    assert_close(params_of(back.class_for("long")), params_of(m.class_for("long")))


def test_whole_tracks_roll_out_whole(fitted):
    vehicles, got = fitted
    tracks = [vehicles["A"].train["short0"], vehicles["A"].train["long0"]]
    runs = got.models["A"].rollout(tracks)
    assert [r.speed.size for r in runs] == [t.speed.size for t in tracks]
    assert_close(runs[1].speed, rollout_windows(got.models["A"].class_for("long"), [tracks[1]], DT, np.inf)[0].speed)


def test_transfer_cases_are_the_known_settings_a_car_never_trained_on_and_are_drawn():
    from federated.report.setting_figures import FIGURE, transfer_cases, transfer_figure

    record = {"cars": {
        "A": {"train_settings": ["short", "unknown"], "law": {"long": {"source": "fleet"}},
              "test_files": {"long_f": "long", "mixed_f": "unknown", "short_f": "short"}},
        "B": {"train_settings": ["long", "short"], "law": {"long": {"source": "own"}}, "test_files": {"long_f": "long"}},
        "C": {"train_settings": ["short"], "law": {}, "test_files": {"medium_f": "medium"}},
    }}
    assert transfer_cases(record) == [("A", "long_f", "long", "fleet"), ("C", "medium_f", "medium", "fallback")]
    track = drive(TRUE["A"], 0, "long", "A", "long_f")
    runs = {m: rollout_windows(vehicle_class("A", scaled_theta(np.asarray(TRUE["A"]), log), True), [track], DT, np.inf)
            for m, log in (("calibrated", 0.0), ("calibrated_setting", LONG["A"]))}
    traces = {m: {"A": {"long_f": r}} for m, r in runs.items()}
    png = transfer_figure("exp", record, traces, DT)
    assert png is not None and png.startswith(b"\x89PNG")  # C's case has no rollouts: A's row alone
    assert FIGURE == "settings/transfer.png"
    assert transfer_figure("exp", {"cars": {"B": record["cars"]["B"]}}, traces, DT) is None  # no transfer case
    assert transfer_figure("exp", record, {}, DT) is None  # nothing rolled out
