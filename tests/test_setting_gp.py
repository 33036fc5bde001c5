"""federated.model.kinds.setting_gp: a car's residual GP with its law per headway setting as the prior mean.

The synthetic fleet of tests/test_setting_law.py (car C never drove the long setting in training):
the conditioning residuals are those of each training segment's own setting law, a segment is
rolled out with its setting's law, and the model file round-trips.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim.recorded.calibration import windows
from tests.numerics import assert_close
from tests.test_setting_law import DT, fleet, laws_of

from federated.federation.builders import vehicle_arrays
from federated.model.driver_model import load_model, save_model
from federated.model.evaluation.recorded_scoring import model_rollouts
from federated.model.evaluation.sampled_rollout import lockstep_track_rollouts
from federated.model.evaluation.uncertainty import one_step
from federated.model.features import make_feature_spec, training_pairs
from federated.model.gp.gaussian_process import GPSpec, conditioning_indices
from federated.model.kinds import setting_law
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.kinds.physics_mean import LawMean
from federated.model.kinds.physics_model import PhysicsDriverModel, one_step_residual
from federated.model.kinds.setting_gp import SettingGPModel, setting_gp
from federated.model.selection import recalibration, setting_frame

FS = make_feature_spec("dynamic", ("gap", "dv", "speed", "leader_accel", "accel"))
CAP = 64


@pytest.fixture(scope="module")
def built():
    vehicles = fleet()
    laws = laws_of(vehicles)
    per_setting = setting_law.setting_laws(vehicles, laws, DT).models
    out = {}
    for car, vd in vehicles.items():
        gp = GPDriverModel(GPSpec(FS.dim, "zero", CAP), FS, law_prior=LawMean(FS, laws[car].vehicle_class, DT),
                           residual_scale=0.6)
        gp.condition(*vehicle_arrays(FS, vd))
        out[car] = (gp, setting_gp(gp, per_setting[car], [vd.train[k] for k in sorted(vd.train)]))
    return vehicles, per_setting, out


def test_conditioning_residuals_are_each_segments_own_setting_law(built):
    """r = t − the law of the row's setting, with the gap seen as gap/λ_s (the reference frame)."""
    vehicles, per_setting, out = built
    gap = FS.inputs.index("gap")
    for car in ("A", "C"):
        gp, sg = out[car]
        laws = per_setting[car]
        zs, rs = [], []
        for k in sorted(vehicles[car].train):
            traj = vehicles[car].train[k]
            x, y = training_pairs(FS, traj, DT)
            law_accel = PhysicsDriverModel(laws.class_for(traj.setting), DT, features=FS).predict_dist(x)[0]
            scaled = x.copy()
            scaled[:, gap] /= math.exp(laws.log_scales[traj.setting])
            zs.append(FS.standardize_x(scaled))
            rs.append(FS.standardize_y(y) - FS.standardize_y(law_accel))
        z, r = np.concatenate(zs), np.concatenate(rs)
        idx = conditioning_indices(len(r), CAP)
        assert_close(sg.cond_z, z[idx], rtol=1e-12, atol=1e-12)  # the rows personalized conditions on
        assert_close(sg.cond_t, r[idx], rtol=1e-9, atol=1e-9)
        assert not np.allclose(sg.cond_t, gp.cond_t)  # the calibrated law's residuals differ
        assert sg.gp.residual_scale == gp.residual_scale and sg.get_shared().keys() == gp.get_shared().keys()


def test_each_segment_rolls_out_with_its_settings_law(built):
    vehicles, per_setting, out = built
    _, sg = out["C"]  # never drove long: its long law is the fleet's scale
    assert per_setting["C"].sources["long"] == "fleet"
    tracks = windows([vehicles["C"].train["short0"], vehicles["C"].test["long9"], vehicles["C"].train["short1"]],
                     30.0, DT)
    got = model_rollouts(sg, tracks, DT)
    for track, run in zip(tracks, got):
        alone = model_rollouts(sg.for_setting(track.setting), [track], DT)[0]
        assert run.speed.shape == track.speed.shape
        assert_close(run.speed, alone.speed, rtol=1e-12, atol=1e-12)
        assert_close(run.gap, alone.gap, rtol=1e-12, atol=1e-12)
    long_law = sg.for_setting("long").law
    assert long_law == per_setting["C"].class_for("long") and long_law.tau > per_setting["C"].class_for("short").tau
    assert sg.for_setting(None).law == sg.gp.law  # an unknown setting: the calibrated law


def test_model_file_round_trip(built, tmp_path):
    _, _, out = built
    _, sg = out["B"]
    path = tmp_path / "B.pt"
    save_model(sg, path, {"vehicle": "B"})
    back = load_model(path)
    assert isinstance(back, SettingGPModel) and back.kind == "gp_physics_setting" and back.frame is sg.frame is True
    state = dict(gap=np.array([20.0, 35.0]), speed=np.array([12.0, 14.0]), leader_speed=np.array([12.5, 13.0]),
                 accel=np.array([0.1, -0.2]), leader_accel=np.array([0.0, 0.3]))
    for setting in ("short", "long", None):
        assert_close(back.for_setting(setting).accel_command(**state), sg.for_setting(setting).accel_command(**state),
                     rtol=1e-12, atol=1e-12)


def test_frame_is_chosen_on_held_out_setting_training_folds(built):
    vehicles, per_setting, out = built
    record = setting_law.setting_laws(vehicles, laws_of(vehicles), DT).record
    folds = record["transfer_folds"]
    assert sorted(folds) == ["A/long", "B/long"]  # the cars that drove long beside short
    gps = {car: gp for car, (gp, _) in out.items()}
    table = setting_frame.frame_table(gps, per_setting, vehicles, folds, DT)
    assert sorted(table) == sorted(folds)
    for key, row in table.items():
        held = [t for t in vehicles[key.split("/")[0]].train.values() if t.setting == "long"]
        assert row["frame"]["rollouts"] == row["raw"]["rollouts"] == len(windows(held, 60.0, DT))
        assert row["frame"] != row["raw"]  # the two readings drive differently
    # the test files are never read: other test data, the same table
    other = {c: dataclasses.replace(vd, test={}) for c, vd in vehicles.items()}
    assert setting_frame.frame_table(gps, per_setting, other, folds, DT) == table


def _fold(speed, gap, crashes=0):
    return {"speed_rmse": speed, "gap_rmse": gap, "crashes": crashes, "rollouts": 1}


@pytest.mark.parametrize("frame, raw, chosen", [
    (_fold(0.2, 2.0), _fold(0.3, 2.0), True),
    (_fold(0.2, 2.3), _fold(0.3, 2.0), False),  # gap more than 10 % worse
    (_fold(0.2, 2.0, 1), _fold(0.3, 2.0), False),  # a crash more
    (_fold(0.3, 2.0), _fold(0.2, 2.0), False),
])
def test_choose_frame_rule(frame, raw, chosen):
    assert setting_frame.choose_frame({"A/long": {"frame": frame, "raw": raw}}) is chosen
    assert setting_frame.choose_frame({}) is True


def test_one_step_and_bands_take_each_segments_setting(built):
    """Scoring a model per setting: one-step predictions, rollout bands and the residual σ all by the
    law of the trajectory's own setting (a long file is not scored by the short law)."""
    vehicles, per_setting, out = built
    law, (_, sg) = per_setting["C"], out["C"]
    long9, short0 = vehicles["C"].test["long9"], vehicles["C"].train["short0"]
    for model in (law, sg):
        for traj in (long9, short0):
            mean, var, y = one_step(model, traj)
            want = one_step(model.for_setting(traj.setting), traj)
            assert_close(mean, want[0], rtol=1e-12, atol=1e-12)
            assert_close(var, want[1], rtol=1e-12, atol=1e-12)
        assert not np.allclose(one_step(model, long9)[0], one_step(model.for_setting("short"), long9)[0])
    # the residual σ of the law: every training file under its own setting's law (here all of them exact)
    own = np.concatenate([np.diff(t.speed) / DT - law.for_setting(t.setting).accel_command(
        gap=t.gap[:-1], speed=t.speed[:-1], leader_speed=t.leader_speed[:-1], accel=t.accel[:-1],
        leader_accel=t.leader_accel[:-1]) for t in vehicles["C"].train_trajectories()])
    assert law.residual_std == pytest.approx(float(np.std(own)), rel=1e-12)
    # bands: the aware members drive each track by its setting's model, on their columns of one stream;
    # a plain member beside them keeps the band it has alone
    tracks = windows([short0, long9], 30.0, DT)
    plain = out["C"][0]
    got = lockstep_track_rollouts([law, sg, plain], tracks, DT, 6, [1, 2, 3], [0.0, 0.5, 0.5])
    assert_bands_close(got[2], lockstep_track_rollouts([plain], tracks, DT, 6, [3], [0.5])[0])
    for i, (model, seed, rho) in enumerate(((law, 1, 0.0), (sg, 2, 0.5))):
        for setting in ("short", "long"):
            alone = lockstep_track_rollouts([model.for_setting(setting)], tracks, DT, 6, [seed], [rho])[0]
            idx = [j for j, t in enumerate(tracks) if t.setting == setting]
            assert idx
            assert_bands_close([got[i][j] for j in idx], [alone[j] for j in idx])


def assert_bands_close(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert_close(x.speeds, y.speeds, rtol=1e-12, atol=1e-12)


def test_fold_models_of_a_model_per_setting_keep_its_laws(built):
    """Recalibration's fold refit: the law's σ over the fold's files by their own settings, the GP conditioned on
    the residuals of each fold file's setting law (what the full model does on all files)."""
    vehicles, per_setting, out = built
    train = vehicles["C"].train_trajectories()
    law, sg = per_setting["C"], out["C"][1]
    fl = recalibration.fold_model(law, train[:1])
    assert isinstance(fl, setting_law.SettingLawModel) and fl.log_scales == law.log_scales
    assert fl.residual_std == pytest.approx(float(np.std(one_step_residual(law, train[:1]))), rel=1e-12)
    fg = recalibration.fold_model(sg, train)
    assert isinstance(fg, SettingGPModel)
    assert_close(fg.cond_t, sg.cond_t, rtol=1e-12, atol=1e-12)  # all the files: the full model's conditioning set
    assert fg.laws is sg.laws
