"""Several independent platoons in one SUMO session (``simulate_platoons``): each platoon's
trajectory is the one ``simulate`` gives it alone; shorter platoons are cropped; collisions,
shared controllers and errors stay with their platoon."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import ACC, AGGRESSIVE, PASSIVE, wave
from test_sim_engine import EMERGENCY_STOP, WEAK

from sim.sumo.controllers import LinearACC
from sim.sumo.engine import Follower, Platoon, SimulationError, simulate, simulate_platoons
from tests.numerics import assert_close

DT = 0.1
NOISY = dataclasses.replace(ACC, noise_gap=0.3, noise_speed=0.05)
LAGGED = dataclasses.replace(PASSIVE, actuator_lag=0.4)


def assert_same_run(batched, alone) -> None:
    assert batched.follower_names == alone.follower_names
    assert batched.speed.shape == alone.speed.shape
    for field in ("time", "leader_speed", "leader_accel", "leader_pos", "speed", "accel", "gap", "pos"):
        assert_close(getattr(batched, field), getattr(alone, field), err_msg=field)
    assert [(c.vehicle, c.leader, c.time) for c in batched.collisions] == \
        [(c.vehicle, c.leader, c.time) for c in alone.collisions]
    for c, d in zip(batched.collisions, alone.collisions):
        assert c.gap == pytest.approx(d.gap, rel=1e-12)


def platoons():
    """Fresh controllers each call (noise generators start anew): four platoons of three lengths."""
    leader = wave()
    shared = LinearACC(AGGRESSIVE)  # one controller for two followers of a platoon: one call a step for both
    return [
        Platoon(leader, [Follower("n1", LinearACC(NOISY, seed=7)), Follower("n2", LinearACC(NOISY, seed=8))]),
        Platoon(leader[:173], [Follower("a1", shared), Follower("p1", LinearACC(LAGGED)), Follower("a2", shared)]),
        Platoon(EMERGENCY_STOP, [Follower("good", LinearACC(ACC)), Follower("weak_av", LinearACC(WEAK))]),
        Platoon(leader[:60], [Follower("r", LinearACC(PASSIVE), initial_gap=12.0, initial_speed=9.0,
                                       initial_accel=0.4)]),
    ]


def test_each_platoon_drives_as_it_does_alone():
    batched = simulate_platoons(platoons(), step_length=DT, on_collision="record", verify_every=1)
    alone = [simulate(p.leader_speeds, p.followers, step_length=DT, on_collision="record") for p in platoons()]
    assert len(batched) == 4
    for b, a in zip(batched, alone):
        assert_same_run(b, a)
    assert [b.speed.shape[0] for b in batched] == [wave().size, 173, EMERGENCY_STOP.size, 60]
    assert batched[2].collisions and not any(b.collisions for i, b in enumerate(batched) if i != 2)


class Probe:
    """A controller shared by followers of several platoons: records the batch it is asked for."""

    def __init__(self):
        self.law = LinearACC(ACC)
        self.sizes: list[int] = []

    def reset(self, state):
        self.law.reset(state)

    def command(self, state, dt):
        self.sizes.append(state.speed.size)
        return self.law.command(state, dt)

    @property
    def accel(self):
        return self.law.accel

    def equilibrium_gap(self, speed):
        return self.law.equilibrium_gap(speed)


def test_a_controller_shared_across_platoons_steps_all_of_them_in_one_call():
    leader = wave()
    probe = Probe()
    batched = simulate_platoons([Platoon(leader, [Follower("x", probe)]), Platoon(leader * 0.8, [Follower("y", probe)]),
                                 Platoon(leader * 0.9, [Follower("z", LinearACC(ACC))])], step_length=DT)
    assert probe.sizes == [2] * (leader.size - 1)
    for b, v in zip(batched, (leader, leader * 0.8, leader * 0.9)):
        assert_same_run(b, simulate(v, [Follower(b.follower_names[0], LinearACC(ACC))], step_length=DT))


def test_a_collision_after_a_short_platoons_end_is_not_its():
    """The weak follower hits its leader ~3 s into the stop: cropped before that, no collision."""
    alone = simulate(EMERGENCY_STOP, [Follower("weak_av", LinearACC(WEAK))], step_length=DT, on_collision="record")
    k = int(round(alone.collisions[0].time / DT))
    short = Platoon(EMERGENCY_STOP[:k - 5], [Follower("weak_av", LinearACC(WEAK))])
    full = Platoon(EMERGENCY_STOP, [Follower("weak_av", LinearACC(WEAK))])
    cut, whole = simulate_platoons([short, full], step_length=DT, on_collision="record")
    assert not cut.collisions and whole.collisions
    assert_same_run(whole, alone)
    with pytest.raises(SimulationError, match=r"collision: follower 'weak_av' ran into 'leader' .* \(platoon 1\)"):
        simulate_platoons([short, full], step_length=DT)


class Broken:
    def reset(self, state):
        pass

    def command(self, state, dt):
        return np.full(state.speed.shape, np.nan)


def test_errors_name_the_platoon():
    good = Platoon(wave(), [Follower("ok", LinearACC(ACC))])
    with pytest.raises(SimulationError, match=r"controller of follower 'bad \(platoon 1\)' returned"):
        simulate_platoons([good, Platoon(wave(), [Follower("bad", Broken(), initial_gap=20.0)])], step_length=DT)
    with pytest.raises(ValueError, match=r"^platoon 1: follower names must be unique"):
        simulate_platoons([good, Platoon(wave(), [Follower("a", LinearACC(ACC)), Follower("a", LinearACC(ACC))])],
                          step_length=DT)
    assert simulate_platoons([], step_length=DT) == []
