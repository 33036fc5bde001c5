"""The SUMO engine: commanded speeds executed exactly, collisions, platoons, TraCI backend."""
from __future__ import annotations

import dataclasses

import libsumo
import numpy as np
import pytest
from conftest import ACC, AGGRESSIVE, PASSIVE, wave
from test_sim_controller import reference

from sim.sumo.controllers import FollowerState, LinearACC
from sim.sumo.engine import Follower, SimulationError, simulate
from tests.numerics import assert_close

DT = 0.1


class Jerky:
    """Commands speed jumps of up to ±1.2 m/s per step (±12 m/s², beyond SUMO's default
    accel/decel/emergencyDecel) and checks, by reading SUMO itself, that SUMO drove exactly
    the previous command and that the engine's gap is SUMO's."""

    def __init__(self):
        self.last: float | None = None
        self.k = 0
        self.checked = 0

    def reset(self, state: FollowerState) -> None:
        self.last, self.k = None, 0

    def command(self, state: FollowerState, dt: float) -> np.ndarray:
        ids = libsumo.vehicle.getIDList()
        (me,) = [v for v in ids if v != "L"]
        if self.last is not None:
            assert libsumo.vehicle.getSpeed(me) == pytest.approx(self.last, abs=1e-12)
            assert state.speed[0] == pytest.approx(self.last, abs=1e-12)
            sumo_gap = libsumo.vehicle.getLanePosition("L") - 5.0 - libsumo.vehicle.getLanePosition(me)
            assert state.gap[0] == pytest.approx(sumo_gap, abs=1e-6)
            self.checked += 1
        self.k += 1
        self.last = 12.0 + 1.2 * np.sin(1.7 * self.k) * (-1) ** self.k
        return np.array([self.last])


def test_sumo_executes_commanded_speeds_exactly():
    ctrl = Jerky()
    leader = np.full(60, 12.0)
    traj = simulate(leader, [Follower("j", ctrl, initial_gap=80.0)], step_length=DT, verify_every=1)
    assert ctrl.checked == 58
    accel = np.diff(traj.speed[:, 0]) / DT
    assert np.abs(accel).max() > 10.0  # far beyond the default vType limits: nothing clamped it


def test_insertion_state_is_row_zero():
    traj = simulate(wave(), [Follower("p", LinearACC(PASSIVE)), Follower("a", LinearACC(AGGRESSIVE), initial_gap=20.0)],
                    step_length=DT)
    assert traj.time[0] == 0.0 and traj.time[1] == pytest.approx(DT)
    assert traj.gap[0].tolist() == pytest.approx([PASSIVE.equilibrium_gap(15.0), 20.0])
    assert traj.speed[0].tolist() == [15.0, 15.0]
    np.testing.assert_allclose(traj.gap, np.column_stack([traj.leader_pos, traj.pos[:, :-1]]) - 5.0 - traj.pos)


def test_initial_speed_starts_the_follower_from_a_recorded_state():
    """A follower 3.6 m/s slower than its leader at t = 0 (the largest offset in OpenACC's starts)."""
    leader = wave()
    lagged = dataclasses.replace(ACC, actuator_lag=0.3)
    traj = simulate(leader, [Follower("rec", LinearACC(lagged), initial_gap=25.0, initial_speed=11.4),
                             Follower("eq", LinearACC(PASSIVE), initial_speed=9.0)], step_length=DT, verify_every=1)
    assert traj.speed[0].tolist() == [11.4, 9.0]  # SUMO was checked to hold these too (verify at t = 0)
    assert traj.gap[0, 0] == 25.0 and traj.gap[0, 1] == pytest.approx(PASSIVE.equilibrium_gap(9.0))
    speed, _ = reference(lagged, leader, DT, 25.0, v0=11.4)
    assert np.max(np.abs(traj.speed[:, 0] - speed)) < 0.02  # the convention of test_sim_controller
    assert abs(traj.speed[1, 0] - traj.speed[0, 0]) < 0.2  # it starts from 11.4 m/s, it does not jump to 15


def test_initial_speed_none_is_the_leader_speed_bit_for_bit():
    leader = wave()
    plain = simulate(leader, [Follower("a", LinearACC(ACC), initial_gap=20.0)], step_length=DT)
    given = simulate(leader, [Follower("a", LinearACC(ACC), initial_gap=20.0, initial_speed=float(leader[0]))],
                     step_length=DT)
    for key in ("speed", "accel", "gap", "pos", "leader_pos"):
        assert np.array_equal(getattr(plain, key), getattr(given, key)), key


@pytest.mark.parametrize("bad", [-1.0, float("nan"), 1e4])
def test_bad_initial_speed_names_the_follower(bad):
    with pytest.raises(ValueError, match=r"follower 'odd': initial speed must be a finite value"):
        simulate(np.full(5, 10.0), [Follower("odd", LinearACC(ACC), initial_speed=bad)], step_length=DT)


WEAK = dataclasses.replace(ACC, name="weak", a_min=-0.5)
EMERGENCY_STOP = np.concatenate([np.full(10, 15.0), np.linspace(15.0, 0.0, 31), np.zeros(60)])


def test_collision_fails_the_run_with_vehicle_time_and_gap():
    with pytest.raises(SimulationError, match=r"collision: follower 'weak_av' ran into 'leader' at t=\d+\.\d\d s, gap -\d"):
        simulate(EMERGENCY_STOP, [Follower("weak_av", LinearACC(WEAK))], step_length=DT)


def test_collision_recorded_at_the_first_overlap():
    traj = simulate(EMERGENCY_STOP, [Follower("good", LinearACC(ACC)), Follower("weak_av", LinearACC(WEAK))],
                    step_length=DT, on_collision="record")
    assert traj.collisions, "the weak-braking follower must hit the car ahead"
    first = traj.collisions[0]
    assert (first.vehicle, first.leader) == ("weak_av", "good")
    k = int(np.flatnonzero(traj.gap[:, 1] < 0)[0])
    assert first.time == pytest.approx(traj.time[k])
    assert first.gap == pytest.approx(traj.gap[k, 1]) and first.gap < 0
    assert traj.gap[:, 0].min() > 0 and all(c.vehicle == "weak_av" for c in traj.collisions)


def test_mixed_platoon_each_follower_obeys_its_own_law():
    leader = wave()
    agg = LinearACC(AGGRESSIVE)
    platoon = [Follower("a1", agg), Follower("p1", LinearACC(PASSIVE)), Follower("a2", agg),
               Follower("c1", LinearACC(dataclasses.replace(ACC, actuator_lag=0.3)))]
    traj = simulate(leader, platoon, step_length=DT, verify_every=1)
    assert traj.follower_names == ("a1", "p1", "a2", "c1")
    assert traj.gap.min() > 3.0
    # the head of the platoon drives exactly as it does alone
    solo = simulate(leader, [Follower("a1", LinearACC(AGGRESSIVE))], step_length=DT)
    np.testing.assert_allclose(traj.speed[:, 0], solo.speed[:, 0], atol=1e-9)
    # each later follower matches the 1 ms reference driven by its predecessor's logged speed
    for i, vc in [(1, PASSIVE), (2, AGGRESSIVE), (3, dataclasses.replace(ACC, actuator_lag=0.3))]:
        ahead = traj.predecessor_speed(i)
        ref_v, _ = reference(vc, ahead, DT, traj.gap[0, i])
        rmse = np.sqrt(np.mean((traj.speed[:, i] - ref_v) ** 2))
        assert rmse <= 0.02, (i, rmse)


def test_traci_backend_gives_the_same_trajectory():
    leader = wave(cruise=1.0, hold=1.0, tail=1.0, rate=2.0)
    followers = lambda: [Follower("p", LinearACC(PASSIVE)), Follower("a", LinearACC(AGGRESSIVE))]  # noqa: E731
    lib = simulate(leader, followers(), step_length=DT, verify_every=1)
    tra = simulate(leader, followers(), step_length=DT, verify_every=1, backend="traci")
    for field in ("speed", "accel", "gap", "pos", "leader_pos"):
        np.testing.assert_allclose(getattr(tra, field), getattr(lib, field), atol=1e-9, err_msg=field)


class NaNAfter:
    def reset(self, state):
        self.k = 0

    def command(self, state, dt):
        self.k += 1
        return np.where(np.arange(state.speed.size) == 1, np.nan if self.k > 3 else 10.0, 10.0)


def test_bad_controller_output_names_the_follower():
    bad = NaNAfter()
    with pytest.raises(SimulationError, match=r"controller of follower 'second' .* non-finite values at t=0\.30 s"):
        simulate(np.full(20, 10.0), [Follower("first", bad, initial_gap=20.0), Follower("second", bad, initial_gap=20.0)],
                 step_length=DT)


def test_bad_arguments():
    with pytest.raises(ValueError, match="needs backend='traci'"):
        simulate(np.full(5, 10.0), [Follower("a", LinearACC(ACC))], step_length=DT, gui=True)
    with pytest.raises(ValueError, match=r"leader_speeds\[2\] = -1.0"):
        simulate(np.array([1.0, 1.0, -1.0]), [Follower("a", LinearACC(ACC))], step_length=DT)
    with pytest.raises(ValueError, match="give initial_gap"):
        simulate(np.full(5, 10.0), [Follower("a", NaNAfter())], step_length=DT)
    with pytest.raises(ValueError, match="unique"):
        simulate(np.full(5, 10.0), [Follower("a", LinearACC(ACC)), Follower("a", LinearACC(ACC))], step_length=DT)


def test_platoon_stops_behind_a_stopping_leader():
    leader = np.concatenate([np.linspace(12.0, 0.0, 41), np.zeros(200)])
    traj = simulate(leader, [Follower(f"p{i}", LinearACC(PASSIVE)) for i in range(3)], step_length=DT, verify_every=1)
    assert traj.speed.min() >= 0.0 and traj.gap.min() > 0.0
    np.testing.assert_allclose(traj.gap[-1], PASSIVE.delta, atol=0.3)  # still creeping in (slow pole −0.41 1/s)


def test_unsafe_initial_gap_is_refused_with_the_follower_named():
    with pytest.raises(SimulationError, match=r"did not insert vehicle\(s\) \['tailgater'\] at t=0 s"):
        simulate(np.full(20, 15.0), [Follower("ok", LinearACC(ACC)), Follower("tailgater", LinearACC(ACC), initial_gap=0.5)],
                 step_length=DT)


class CheckedLinearACC(LinearACC):
    """LinearACC through the generic per-step ``command`` path (overriding ``command``
    keeps the engine off the ``LinearACC.bind`` fast path)."""

    def command(self, state: FollowerState, dt: float) -> np.ndarray:
        return super().command(state, dt)


@pytest.mark.parametrize("cls", [PASSIVE, dataclasses.replace(ACC, actuator_lag=0.3, noise_gap=0.2, noise_speed=0.05)])
def test_bind_fast_path_equals_command(cls):
    """The engine's in-place fast path (LinearACC.bind) gives the same numbers, to rounding,
    as LinearACC.command stepped through FollowerState, noise draws included."""
    runs = []
    for controller_type in (LinearACC, CheckedLinearACC):
        ctrl = controller_type(cls, seed=5)
        followers = [Follower(f"f{i}", ctrl) for i in range(4)]
        runs.append(simulate(wave(), followers, step_length=DT, seed=5))
    fast, checked = runs
    for field in ("speed", "accel", "gap", "pos"):
        assert_close(getattr(fast, field), getattr(checked, field), err_msg=field)
