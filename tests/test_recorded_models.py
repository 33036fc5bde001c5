"""Recorded experiments, model side: multi-segment datasets, the calibrated model file, the
physics-mean GP, residual-scale choice, rollout scoring in windows with crash counts."""
from __future__ import annotations

import json

import numpy as np
import pytest

from sim.datasets.trace import Trace, as_trace
from sim.recorded.calibration import rollout_windows
from sim.config.experiment import VehicleClass
from sim.sumo.controllers import LinearACC
from sim.sumo.engine import Follower, simulate

from federated.data import DataError, VehicleData, load_experiment
from federated.model.driver_model import FORMAT, ModelFileError, load_model, save_model
from federated.model.features import make_feature_spec, training_pairs
from federated.model.gp.gaussian_process import GPSpec
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.kinds.physics_mean import LawMean
from federated.model.kinds.physics_model import LAW_INPUTS, PhysicsDriverModel
from federated.model.evaluation.recorded_scoring import batched_rollout, score_file
from federated.model.selection import residual_scale
from federated.model.folds import training_folds

from tests.conftest import wave
from tests.numerics import assert_close

DT = 0.1
LAGGED = VehicleClass(name="CAR_A", K=(0.08, 0.4, 0.0), tau=1.2, delta=8.0, a_min=-6.0, a_max=4.0, actuator_lag=0.6)
NOLAG = VehicleClass(name="CAR_B", K=(0.1, 0.5, 0.0), tau=1.0, delta=6.0, a_min=-6.0, a_max=4.0)
FEATURES = make_feature_spec("dynamic", LAW_INPUTS)


def drive(vc: VehicleClass, leader: np.ndarray, vehicle: str = "CAR_A", scenario: str = "f", segment: int = 0) -> Trace:
    """A follower of ``vc`` behind ``leader`` (sim.sumo.engine, LinearACC) as a dataset trajectory."""
    gap0 = vc.delta + vc.tau * leader[0]
    traj = simulate(leader, [Follower("f", LinearACC(vc), initial_gap=gap0)], step_length=DT)
    v = traj.speed[:, 0]
    la = np.append(np.diff(leader) / DT, 0.0)
    acc = np.concatenate([[0.0], np.diff(v) / DT])
    return Trace(vehicle, scenario, DT, np.arange(v.size) * DT, leader.copy(), la, v, acc, traj.gap[:, 0].copy(), segment)


# ------------------------------------------------------------------ calibrated model file
@pytest.mark.parametrize("vc", [LAGGED, NOLAG])
def test_calibrated_model_file_round_trip_and_drives_like_the_class(vc, tmp_path):
    model = PhysicsDriverModel(vc, DT, residual_std=0.05)
    save_model(model, tmp_path / "c.pt")
    back = load_model(tmp_path / "c.pt")
    assert isinstance(back, PhysicsDriverModel) and back.kind == "linear_acc"
    assert back.vehicle_class == vc and back.residual_std == 0.05 and back.features == model.features
    import torch
    payload = torch.load(tmp_path / "c.pt", weights_only=True)
    assert payload["kind"] == "linear_acc" and payload["class"] == vc.as_dict() and payload["format"] == FORMAT
    # the engine with LinearACC(model.vehicle_class) reproduces the exact rollout of the file's class
    traj = drive(back.vehicle_class, wave(), vehicle=vc.name)
    exact = rollout_windows(vc, [traj], DT, np.inf)[0]
    np.testing.assert_allclose(exact.speed, traj.speed, atol=1e-6)
    # accel_command (stateless: ā fed back) follows the law closely; exactly without lag
    run = batched_rollout(back.accel_command, [as_trace(traj)], DT)[0]
    err = np.sqrt(np.mean((run.speed - traj.speed) ** 2))
    assert err < (1e-6 if vc.actuator_lag == 0 else 0.02), err


def test_load_model_refuses_an_unknown_kind(tmp_path):
    import io
    import torch
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "kind": "nope", "about": {}}, buf)
    (tmp_path / "x.pt").write_bytes(buf.getvalue())
    with pytest.raises(ValueError, match="unknown model kind 'nope'"):
        load_model(tmp_path / "x.pt")


# ------------------------------------------------------------------ physics-mean GP
def _physics(vc, mean="zero", scale=1.0):
    return GPDriverModel(GPSpec(FEATURES.dim, mean, 128), FEATURES, law_prior=LawMean(FEATURES, vc, DT), residual_scale=scale)


@pytest.mark.parametrize("vc", [LAGGED, NOLAG])
def test_physics_mean_predicts_the_law_when_the_residual_is_zero(vc):
    traj = drive(vc, wave())
    model = _physics(vc)
    x, _ = training_pairs(FEATURES, traj, DT)
    law = PhysicsDriverModel(vc, DT).accel_command(gap=x[:, 0], speed=x[:, 2], leader_speed=x[:, 1] + x[:, 2],
                                                   leader_accel=x[:, 3], accel=x[:, 4])
    z = FEATURES.standardize_x(x)
    model.condition(z, FEATURES.standardize_y(law))  # targets = the law: residual exactly 0
    np.testing.assert_allclose(model.predict(x), law, atol=1e-9)


def test_physics_mean_scales_the_residual_and_round_trips(tmp_path):
    traj = drive(LAGGED, wave())
    x, y = training_pairs(FEATURES, traj, DT)
    z, t = FEATURES.standardize_x(x), FEATURES.standardize_y(y + 0.3 * np.sin(x[:, 0]))  # a residual to learn
    full, zero, half = _physics(LAGGED, scale=1.0), _physics(LAGGED, scale=0.0), _physics(LAGGED, scale=0.5)
    for m in (full, zero, half):
        m.condition(z, t)
    law = zero.predict(x)
    np.testing.assert_allclose(half.predict(x) - law, 0.5 * (full.predict(x) - law), atol=1e-12)
    assert np.abs(full.predict(x) - law).max() > 0.1  # the residual is there
    np.testing.assert_allclose(law, PhysicsDriverModel(LAGGED, DT).accel_command(
        gap=x[:, 0], speed=x[:, 2], leader_speed=x[:, 1] + x[:, 2], leader_accel=x[:, 3], accel=x[:, 4]), atol=1e-12)
    save_model(half, tmp_path / "g.pt")
    back = load_model(tmp_path / "g.pt")
    assert back.kind == "gp_physics" and back.residual_scale == 0.5 and back.law == LAGGED
    np.testing.assert_allclose(back.predict(x), half.predict(x), atol=1e-12)
    # the shared record is the residual GP's only
    assert set(half.get_shared()) == {"log_sigma_o", "log_lengthscale", "log_sigma_eps"}
    assert set(_physics(LAGGED, "linear").get_shared()) == {"log_sigma_o", "log_lengthscale", "log_sigma_eps", "mean_weights"}


def _tampered(tmp_path, model, edit) -> pytest.ExceptionInfo:
    """Save ``model``, apply ``edit`` to its payload, and return load_model's ModelFileError."""
    import torch
    save_model(model, tmp_path / "m.pt", about={"vehicle": "CAR_A"})
    payload = torch.load(tmp_path / "m.pt", weights_only=True)
    edit(payload)
    torch.save(payload, tmp_path / "m.pt")
    with pytest.raises(ModelFileError) as err:
        load_model(tmp_path / "m.pt")
    assert str(tmp_path / "m.pt") in str(err.value)
    return err


def test_load_model_checks_every_kind(tmp_path):
    """A law-prior GP's parameters and conditioning set, and a law's coefficients, are checked like the GP's."""
    import torch
    traj = drive(LAGGED, wave())
    x, y = training_pairs(FEATURES, traj, DT)
    gp = _physics(LAGGED)
    gp.condition(FEATURES.standardize_x(x), FEATURES.standardize_y(y))
    err = _tampered(tmp_path, gp, lambda p: p["state_dict"]["log_sigma_eps"].fill_(1e6))
    assert "log_sigma_eps" in str(err.value) and "out of range" in str(err.value)
    err = _tampered(tmp_path, gp, lambda p: p["state_dict"]["cond_r"].fill_(float("nan")))
    assert "non-finite" in str(err.value)
    err = _tampered(tmp_path, gp, lambda p: p["state_dict"].__setitem__("cond_r", torch.zeros(3, dtype=torch.float64)))
    assert "shapes" in str(err.value)
    err = _tampered(tmp_path, PhysicsDriverModel(LAGGED, DT, 0.05), lambda p: p["class"].__setitem__("tau", float("nan")))
    assert "non-finite" in str(err.value)


def test_physics_mean_needs_the_law_inputs():
    with pytest.raises(ValueError, match="needs input 'accel'"):
        LawMean(make_feature_spec("dynamic"), LAGGED, DT)


def test_residual_scale_choice_reads_training_files_only_and_refuses_crashes():
    trajs = {f"f{i}": drive(LAGGED, wave(high=15 - i, low=5 + i), scenario=f"f{i}") for i in range(3)}
    vd = VehicleData("CAR_A", "recorded", trajs, {})
    names = [n for n, _, _ in training_folds(vd)]
    assert names == ["f0", "f1", "f2"]
    one = VehicleData("CAR_A", "recorded", {"f0": trajs["f0"]}, {})
    assert [n for n, _, _ in training_folds(one)] == ["first half", "second half"]
    table = {0.0: {"speed_rmse": 0.5, "gap_rmse": 2.0, "crashes": 0},
             0.5: {"speed_rmse": 0.4, "gap_rmse": 2.1, "crashes": 0},
             1.0: {"speed_rmse": 0.3, "gap_rmse": 2.0, "crashes": 1}}
    assert residual_scale.pick(table) == 0.5  # c = 1 crashed; 2.1 m is within 10 %
    table[0.5]["gap_rmse"] = 2.3
    assert residual_scale.pick(table) == 0.0
    model = _physics(LAGGED)
    tab = residual_scale.scale_table(model, vd, DT, (0.0, 1.0))
    assert set(tab) == {0.0, 1.0} and all(s["rollouts"] >= 3 for s in tab.values())
    assert tab[0.0]["speed_rmse"] < 0.05  # the law on its own data


def test_a_cars_models_rolled_out_together_score_as_each_alone():
    """scale_tables steps several models of a car as one batch: each table is the model's own scale_table."""
    trajs = {f"f{i}": drive(LAGGED, wave(high=15 - i, low=5 + i), scenario=f"f{i}") for i in range(3)}
    vd = VehicleData("CAR_A", "recorded", trajs, {})
    zero, linear = _physics(LAGGED), _physics(LAGGED, mean="linear")
    linear.set_shared({**linear.get_shared(), "log_lengthscale": np.full(FEATURES.dim, -0.5),
                       "mean_weights": np.linspace(-0.2, 0.2, FEATURES.dim + 1)})
    together = residual_scale.scale_tables({"zero": zero, "linear": linear}, vd, DT, (0.0, 0.5, 1.0))
    for name, model in (("zero", zero), ("linear", linear)):
        alone = residual_scale.scale_table(model, vd, DT, (0.0, 0.5, 1.0))
        assert together[name].keys() == alone.keys()
        for c in alone:
            assert together[name][c]["rollouts"] == alone[c]["rollouts"] and together[name][c]["crashes"] == alone[c]["crashes"]
            assert_close([together[name][c]["speed_rmse"], together[name][c]["gap_rmse"]],
                         [alone[c]["speed_rmse"], alone[c]["gap_rmse"]], rtol=1e-12, atol=1e-12)
    assert together["zero"][1.0] != together["linear"][1.0]  # two different models: two different tables


# ------------------------------------------------------------------ scoring
class ConstantAccel:
    """a(t) = const: the rollout is known in closed form."""

    def __init__(self, a):
        self.a = a

    def accel_command(self, **state):
        return np.full(np.shape(state["speed"]), self.a)


def _track(n, v=10.0, vl=10.0, gap=20.0):
    return Trace("C", "s", DT, np.arange(n) * DT, np.full(n, vl), np.zeros(n), np.full(n, v), np.zeros(n), np.full(n, gap))


def test_window_scoring_and_crash_counting_on_constructed_cases():
    # follower accelerates at 1 m/s² behind a 10 m/s leader from gap 20 m: the gap closes as ½t², below 0 at t ≈ 6.3 s
    seg = _track(1500)  # 150 s: two 60 s windows + a 30 s remainder that forms its own (≥ 30 s) window
    entry, whole = score_file(ConstantAccel(1.0), [seg], DT)
    assert entry["windows"] == 3
    assert entry["crashes_whole"] == 1 and entry["crashes_windows"] == 3  # every window starts at 20 m and closes it
    t = np.arange(600) * DT
    expected_v = 10.0 + t
    np.testing.assert_allclose(entry["speed_rmse_windows"], np.sqrt(np.mean(np.concatenate([(expected_v - 10) ** 2] * 2 + [(expected_v[:300] - 10) ** 2]))), rtol=1e-9)
    # holding speed: no error, no crash
    entry, _ = score_file(ConstantAccel(0.0), [seg], DT)
    assert entry["speed_rmse_windows"] == 0 and entry["gap_rmse_whole"] == 0 and entry["crashes_windows"] == 0
    # two segments of one file are scored together (pooled samples)
    other = _track(300)
    other.speed[1:] = 11.0  # the rollout holds 10 m/s: 1 m/s off on 299 of its 300 samples
    entry, whole = score_file(ConstantAccel(0.0), [_track(600), other], DT)
    assert len(whole) == 2 and entry["windows"] == 2
    assert entry["speed_rmse_whole"] == pytest.approx(np.sqrt(299 / 900))


def test_a_window_starts_from_the_recorded_state():
    seg = _track(1200)
    seg.speed[600:] = 12.0  # the recording jumps; the second window must start at 12 m/s
    entry, _ = score_file(ConstantAccel(0.0), [seg], DT)
    assert entry["speed_rmse_windows"] == 0.0
    assert entry["speed_rmse_whole"] == pytest.approx(np.sqrt(0.5 * 4.0))


# ------------------------------------------------------------------ multi-segment datasets
def _write(folder, files: dict, vehicles: dict):
    folder.mkdir(parents=True)
    entries = {}
    for name, (entry, rows) in files.items():
        lines = ["time,leader_speed,leader_accel,speed,accel,gap,leader_pos,pos"]
        lines += [f"{k * DT:.1f},10,0,10,0,20,{20 + k},{k}" for k in range(rows)]
        (folder / name).write_text("\n".join(lines) + "\n")
        entries[name] = {**entry, "rows": rows}
    (folder / "manifest.json").write_text(json.dumps({"experiment": "rec", "step_length": DT, "classes": {},
                                                      "vehicles": vehicles, "files": entries}))


def test_multi_segment_recorded_datasets(tmp_path):
    base = {"vehicle": "CAR_A", "role": "train", "roles": ["train"]}
    files = {"CAR_A__p12~s0.csv": ({**base, "scenario": "p12", "segment": 0, "segments": 2}, 30),
             "CAR_A__p12~s1.csv": ({**base, "scenario": "p12", "segment": 1, "segments": 2}, 40),
             "CAR_A__p14.csv": ({**base, "scenario": "p14", "segment": 0, "segments": 1}, 20),
             "CAR_A__p25.csv": ({"vehicle": "CAR_A", "scenario": "p25", "role": "test", "roles": ["test"],
                                 "segment": 0, "segments": 1}, 25)}
    vehicles = {"CAR_A": {"class": "recorded", "train": ["p12", "p14"], "test": ["p25"]}}
    _write(tmp_path / "d", files, vehicles)
    data = load_experiment(tmp_path / "d")
    vd = data.vehicles["CAR_A"]
    assert vd.class_name == "recorded" and sorted(vd.train) == ["p12~s0", "p12~s1", "p14"]
    segs = vd.segments("train")
    assert list(segs) == ["p12", "p14"] and [t.speed.size for t in segs["p12"]] == [30, 40]
    assert [t.segment for t in segs["p12"]] == [0, 1] and all(t.scenario == "p12" for t in segs["p12"])
    assert list(vd.segments("test")) == ["p25"]
    # a segment file whose name does not say its segment is refused, naming it
    bad = dict(files)
    bad["CAR_A__p12.csv"] = bad.pop("CAR_A__p12~s1.csv")
    _write(tmp_path / "e", bad, vehicles)
    with pytest.raises(DataError, match=r"CAR_A__p12\.csv.*segment 1"):
        load_experiment(tmp_path / "e")
