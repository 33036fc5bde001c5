"""Replay runs side by side: LearnedFleet steps many models as their own controllers would, and
drive_all's runs (one SUMO session for many) equal each run alone, failures and collisions included."""
from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
from conftest import ACC, wave
from test_replay_learned_controller import PASSIVE, as_columns, random_state, trained_model, true_run
from test_sim_engine import EMERGENCY_STOP, WEAK

from federated.model.features import make_feature_spec, training_pairs
from federated.model.gp.gaussian_process import GPSpec
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.kinds.physics_mean import LawMean
from federated.model.kinds.physics_model import LAW_INPUTS
from federated.replay import runs as replay_runs
from federated.replay.learned_controller import LearnedController, LearnedFleet
from federated.replay.runs import Drive, drive_all
from sim.sumo.controllers import FollowerState, LinearACC
from sim.sumo.engine import SimulationError
from tests.numerics import assert_close

DT = 0.1
LAW_FEATURES = make_feature_spec("dynamic", LAW_INPUTS)


def law_prior_model() -> GPDriverModel:
    """A GP on the residual of PASSIVE's own law (a LawMean prior: not a plain GP, no folded fast path)."""
    x, y = training_pairs(LAW_FEATURES, as_columns(true_run(PASSIVE, wave())), DT)
    model = GPDriverModel(GPSpec(LAW_FEATURES.dim, "zero", 128), LAW_FEATURES, law_prior=LawMean(LAW_FEATURES, PASSIVE, DT))
    model.condition(LAW_FEATURES.standardize_x(x), LAW_FEATURES.standardize_y(y + 0.2 * np.sin(x[:, 0])))
    return model


@pytest.fixture(scope="module")
def models():
    return {"zero": trained_model("dynamic", "zero"), "linear": trained_model("dynamic", "linear"),
            "paper": trained_model("paper", "linear"), "law": law_prior_model()}


def block(state: FollowerState, ix: slice) -> FollowerState:
    return FollowerState(state.time, state.gap[ix], state.speed[ix], state.accel[ix], state.leader_speed[ix],
                         state.leader_accel[ix])


def test_fleet_gives_each_block_its_own_controllers_commands(models):
    order = ["zero", "linear", "law", "zero", "paper", "law", "linear"]
    sizes = [1, 8, 1, 3, 2, 8, 1]
    fleet = LearnedFleet([models[m] for m in order], sizes)
    state = random_state(sum(sizes), seed=4)
    fleet.reset(state)
    speed = fleet.command(state, DT)
    start = 0
    for name, size in zip(order, sizes):
        part = slice(start, start + size)
        alone = LearnedController(models[name])
        alone.reset(block(state, part))
        assert_close(speed[part], alone.command(block(state, part), DT), err_msg=f"{name} x{size}")
        assert_close(fleet.accel[part], alone.accel, err_msg=f"{name} x{size}")
        start += size
    with pytest.raises(ValueError, match="3 models but 2 block sizes"):
        LearnedFleet([models["zero"]] * 3, [1, 1])
    with pytest.raises(ValueError, match="drives 24 followers, not 5"):
        fleet.reset(random_state(5))


def assert_same_run(batched, alone) -> None:
    for field in ("leader_speed", "speed", "accel", "gap", "pos"):
        assert_close(getattr(batched, field), getattr(alone, field), err_msg=field)
    assert [(c.vehicle, c.leader, c.time) for c in batched.collisions] == \
        [(c.vehicle, c.leader, c.time) for c in alone.collisions]


def test_runs_side_by_side_equal_each_run_alone(models):
    leader = wave()
    drives = [
        Drive(leader, "v", 20.0, model=models["zero"]),
        Drive(leader[:150], "v", 18.0, model=models["law"], initial_speed=12.0, initial_accel=0.3),
        Drive(leader, "v", 20.0, law=functools.partial(LinearACC, dataclasses.replace(ACC, noise_gap=0.2), seed=5)),
        Drive(leader * 0.9, "p", 16.0, model=models["linear"], followers=4),
        Drive(leader, "v", 20.0, model=models["paper"]),
    ]
    together = drive_all(drives, DT)
    for drive, run in zip(drives, together):
        assert run.follower_names == tuple(drive.names())
        assert_same_run(run, drive.alone(DT, 0))


def runaway_model(models) -> GPDriverModel:
    """A real GP conditioned on absurd targets (10⁴ standard deviations): it commands ~10³ m/s at once."""
    spec = make_feature_spec("dynamic")
    model = GPDriverModel(GPSpec(spec.dim, "zero", 64), spec, params=models["zero"].get_shared())
    rng = np.random.default_rng(0)
    model.condition(rng.normal(size=(64, spec.dim)), np.full(64, 1e4))
    return model


def test_a_runaway_model_fails_its_run_alone_in_its_own_words(models, monkeypatch):
    sessions = []
    real_session = replay_runs._session
    monkeypatch.setattr(replay_runs, "_session", lambda *a: sessions.append(1) or real_session(*a))
    leader = wave()
    good = Drive(leader, "v", 20.0, model=models["zero"])
    bad = Drive(leader, "v", 20.0, model=runaway_model(models))
    with pytest.raises(SimulationError) as alone:
        bad.alone(DT, 0)
    first, failed, last = drive_all([good, bad, good], DT)
    assert sessions == [1]  # one session for the three, then each alone
    assert isinstance(failed, SimulationError) and str(failed) == str(alone.value)
    assert_same_run(first, good.alone(DT, 0))
    assert_same_run(last, good.alone(DT, 0))


def test_a_collided_run_reports_the_collisions_it_has_alone(monkeypatch):
    """SUMO reports a collision as it checks the lanes, so a run's count of onsets beside others may
    differ from its count alone: a collided run is driven again alone."""
    weak = functools.partial(LinearACC, WEAK)
    crash = Drive(EMERGENCY_STOP, "p", 30.0, law=weak, followers=4)
    calm = Drive(np.full(EMERGENCY_STOP.size, 15.0), "v", 40.0, law=functools.partial(LinearACC, ACC))
    alone = crash.alone(DT, 0)
    assert alone.collisions
    monkeypatch.setattr(replay_runs, "PLATOONS_PER_SESSION", 2)
    reran = []
    real_alone = Drive.alone
    monkeypatch.setattr(Drive, "alone", lambda self, *a: reran.append(self.name) or real_alone(self, *a))
    crashed, quiet, crashed_again = drive_all([crash, calm, crash], DT)
    assert reran == ["p", "p"]  # the collided runs only
    assert_same_run(crashed, alone)
    assert_same_run(crashed_again, alone)
    assert not quiet.collisions
