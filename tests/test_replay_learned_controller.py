"""The learned-model adapter: same numbers as the model itself, batched, and it drives in SUMO."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from federated.federation.client import ClientSettings, VehicleClient
from federated.model.features import make_feature_spec, training_pairs
from federated.model.gp.gaussian_process import GPSpec
from federated.replay.learned_controller import LearnedController
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.gp.training import SGDSettings
from sim.config.experiment import VehicleClass
from sim.sumo.controllers import FollowerState, LinearACC
from sim.sumo.engine import Follower, simulate

DT = 0.1
torch.set_num_threads(1)  # small Cholesky steps: one thread is fastest (as the training pipeline runs)
PASSIVE = VehicleClass(name="passive", K=(10.0, 0.01, -0.01), tau=2.5, delta=7.0, a_min=-4.0, a_max=2.5)
AGGRESSIVE = VehicleClass(name="aggressive", K=(0.01, 10.0, -0.01), tau=0.5, delta=5.0, a_min=-4.0, a_max=2.5)


def oscillation() -> np.ndarray:
    t = np.arange(0.0, 30.0, DT)
    return np.interp(t, [0, 5, 10, 15, 20, 30], [15, 15, 10, 10, 15, 15])


def true_run(vc: VehicleClass, leader: np.ndarray):
    return simulate(leader, [Follower("v", LinearACC(vc))], step_length=DT)


def as_columns(traj) -> SimpleNamespace:
    return SimpleNamespace(gap=traj.gap[:, 0], speed=traj.speed[:, 0], leader_speed=traj.leader_speed,
                           accel=traj.accel[:, 0], leader_accel=traj.leader_accel)


def trained_model(preset: str, mean: str, vc: VehicleClass = PASSIVE, rounds: int = 4) -> GPDriverModel:
    """A GP trained (Alg. 2, a few blocks) on a real SUMO run of ``vc`` behind the oscillation."""
    features = make_feature_spec(preset)
    x, y = training_pairs(features, as_columns(true_run(vc, oscillation())), DT)
    template = GPDriverModel(GPSpec(features.dim, mean, 512), features)
    settings = ClientSettings(local_steps=25, sgd=SGDSettings(lr=0.05, batch_size=128), seed=3)
    client = VehicleClient("v", template, features.standardize_x(x), features.standardize_y(y), settings)
    return client.train_local(rounds)


def random_state(n: int, seed: int = 0) -> FollowerState:
    rng = np.random.default_rng(seed)
    return FollowerState(time=1.0, gap=rng.uniform(5, 60, n), speed=rng.uniform(5, 20, n), accel=rng.normal(0, 1, n),
                         leader_speed=rng.uniform(5, 20, n), leader_accel=rng.normal(0, 1, n))


@pytest.fixture(scope="module")
def dynamic_models():
    return {mean: trained_model("dynamic", mean) for mean in ("zero", "linear")}


@pytest.mark.parametrize("mean", ["zero", "linear"])
def test_dynamic_adapter_equals_model_accel_command(dynamic_models, mean):
    model = dynamic_models[mean]
    state = random_state(7)
    direct = model.accel_command(gap=state.gap, speed=state.speed, leader_speed=state.leader_speed,
                                 accel=state.accel, leader_accel=state.leader_accel)
    ctrl = LearnedController(model)
    speed = ctrl.command(state, DT)
    np.testing.assert_allclose(ctrl.predict(state, DT), direct, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(speed, np.maximum(state.speed + DT * direct, 0.0), rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(ctrl.accel, (speed - state.speed) / DT, atol=1e-9)
    # the torch-free fast path and the model's own predict agree
    np.testing.assert_allclose(LearnedController(model, fast=False).command(state, DT), speed, rtol=1e-12, atol=1e-10)


def test_batched_command_equals_one_follower_at_a_time(dynamic_models):
    ctrl = LearnedController(dynamic_models["linear"])
    state = random_state(5, seed=1)
    batched = ctrl.command(state, DT)
    single = [LearnedController(dynamic_models["linear"]).command(
        FollowerState(state.time, *(np.atleast_1d(getattr(state, f)[i]) for f in
                                    ("gap", "speed", "accel", "leader_speed", "leader_accel"))), DT)[0]
        for i in range(5)]
    np.testing.assert_allclose(batched, single, rtol=1e-12)


def test_paper_adapter_maps_the_leader_speed_at_the_end_of_the_step():
    model = trained_model("paper", "linear", vc=AGGRESSIVE)
    state = random_state(6, seed=2)
    direct = model.predict((state.leader_speed + DT * state.leader_accel)[:, None])
    np.testing.assert_allclose(LearnedController(model).command(state, DT), np.maximum(direct, 0.0), rtol=1e-10)


def test_command_never_reverses():
    features = make_feature_spec("dynamic")
    spec = GPSpec(features.dim, "linear", 512)
    model = GPDriverModel(spec, features)
    params = model.get_shared()
    params["mean_weights"][0] = -3.0  # prior mean −3 m/s² everywhere (target scale 1 m/s²)
    model.set_shared(params)
    model.condition(np.zeros((3, features.dim)), np.full(3, -3.0))
    state = FollowerState(0.0, gap=np.array([3.0, 20.0]), speed=np.array([0.1, 10.0]), accel=np.zeros(2),
                          leader_speed=np.array([0.0, 10.0]), leader_accel=np.zeros(2))
    ctrl = LearnedController(model)
    np.testing.assert_allclose(ctrl.predict(state, DT), -3.0, atol=1e-6)
    np.testing.assert_allclose(ctrl.command(state, DT), [0.0, 10.0 - 0.3], atol=1e-6)
    np.testing.assert_allclose(ctrl.accel, [-1.0, -3.0], atol=1e-5)  # what was applied, not what was asked


def test_learned_model_drives_close_to_its_true_class_in_sumo(dynamic_models):
    leader = oscillation()
    truth = true_run(PASSIVE, leader)
    ctrl = LearnedController(dynamic_models["linear"])
    replay = simulate(leader, [Follower("v", ctrl, initial_gap=PASSIVE.equilibrium_gap(leader[0]))],
                      step_length=DT, on_collision="record")
    assert not replay.collisions
    speed_rmse = float(np.sqrt(np.mean((replay.speed[:, 0] - truth.speed[:, 0]) ** 2)))
    gap_rmse = float(np.sqrt(np.mean((replay.gap[:, 0] - truth.gap[:, 0]) ** 2)))
    # trained on this very run: a timing slip (state of the wrong step, leader speed of the
    # wrong end of the step) would show as centimetres per second of error
    assert speed_rmse < 0.01 and gap_rmse < 0.05
    # and it is not trivially the leader's trace: the passive class lags its leader
    assert np.sqrt(np.mean((truth.speed[:, 0] - leader) ** 2)) > 0.3


@pytest.mark.parametrize("vc", [
    VehicleClass(name="amplifying", K=(1.0, 0.1, 0.0), tau=0.5, delta=5.0, a_min=-5.0, a_max=3.0),
    VehicleClass(name="lagged", K=(0.2, 0.6, -0.01), tau=1.2, delta=5.0, a_min=-5.0, a_max=3.0, actuator_lag=0.5),
], ids=lambda c: c.name)
def test_learned_model_of_an_amplifying_class_amplifies_in_a_platoon(vc):
    """Trained on one follower's run, the GP drives 8 followers: the platoon check flags it as it flags the class."""
    from federated.replay.wreck import WreckStop
    from sim.stability import class_stability, empirical_string_stability, padded_leader

    assert not class_stability(vc).string_stable
    features = make_feature_spec("dynamic")
    x, y = training_pairs(features, as_columns(true_run(vc, oscillation())), DT)
    template = GPDriverModel(GPSpec(features.dim, "linear", 512), features)
    client = VehicleClient("v", template, features.standardize_x(x), features.standardize_y(y),
                           ClientSettings(local_steps=25, sgd=SGDSettings(lr=0.05, batch_size=128), seed=1))
    leader, start = padded_leader(oscillation(), DT, settle=5.0, tail=40.0)
    learned = empirical_string_stability(leader, WreckStop(LearnedController(client.train_local(3))), step_length=DT,
                                         measure_from=start, initial_gap=vc.equilibrium_gap(leader[0]))
    assert learned.amplitude_ratio > 1.05 and not learned.string_stable
    assert learned.amplitudes[-1] > learned.amplitudes[0]


@pytest.mark.parametrize("preset,fast", [("dynamic", True), ("dynamic", False), ("paper", True)])
def test_bind_on_records_equals_command(dynamic_models, preset, fast):
    """advance(k) on record arrays writes row k+1 exactly as command() on row k's FollowerState."""
    model = dynamic_models["linear"] if preset == "dynamic" else trained_model("paper", "linear", vc=AGGRESSIVE)
    leader = oscillation()
    driver = LearnedController(model)  # one controller for the three followers: batched
    platoon = [Follower(f"f{i}", driver, initial_gap=PASSIVE.equilibrium_gap(leader[0])) for i in range(3)]
    traj = simulate(leader, platoon, step_length=DT, on_collision="record")  # realistic SUMO records
    speed = np.column_stack([traj.leader_speed, traj.speed])
    accel = np.column_stack([traj.leader_accel, traj.accel])
    gap = np.ascontiguousarray(traj.gap)
    bound, reference = LearnedController(model, fast=fast), LearnedController(model)
    rec_speed, rec_accel = speed.copy(), accel.copy()
    advance = bound.bind(gap, rec_speed, rec_accel, DT)
    for k in range(traj.time.size - 1):
        rec_speed[k], rec_accel[k] = speed[k], accel[k]  # row k as SUMO had it
        advance(k)
        state = FollowerState(k * DT, gap[k], speed[k, 1:], accel[k, 1:], speed[k, :-1], accel[k, :-1])
        np.testing.assert_allclose(rec_speed[k + 1, 1:], reference.command(state, DT), rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(rec_accel[k + 1, 1:], reference.accel, rtol=1e-12, atol=1e-10)
        assert np.shares_memory(bound.accel, rec_accel)  # a view of the record row, not a copy


def test_bind_rejects_a_non_finite_command():
    features = make_feature_spec("dynamic")
    model = GPDriverModel(GPSpec(features.dim, "linear", 512), features)
    model.condition(np.zeros((2, features.dim)), np.zeros(2))
    ctrl = LearnedController(model, fast=False)  # the model's own predict: no finiteness guarantee
    gap = np.array([[10.0], [10.0]])
    speed = np.array([[10.0, np.nan], [10.0, 0.0]])  # a NaN own speed poisons the prediction
    accel = np.zeros((2, 2))
    with pytest.raises(FloatingPointError, match="non-finite"):
        ctrl.bind(gap, speed, accel, DT)(0)
