"""LinearACC through real SUMO against an independent 1 ms integration of Eq. 1-2."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import ACC, AGGRESSIVE, PASSIVE, wave

from sim.sumo.controllers import FollowerState, LinearACC
from sim.sumo.engine import Follower, simulate

DT = 0.1


def reference(vc, leader: np.ndarray, dt: float, gap0: float, h: float = 1e-3,
              v0: float | None = None, a0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(speed, accel) at the samples: 1 ms explicit steps of Eq. 1-2, leader speed linear between samples.

    The follower starts at ``v0`` (None: the leader's first speed), acceleration ``a0`` (the
    actuator's state with lag; without lag a is algebraic and a0 only labels row 0).

    Written out by hand (no sim code): a = clip((k_s·Δd + k_v·Δv)/(1 − k_a)) without lag,
    ȧ = (clip(k_s·Δd + k_v·Δv + k_a·a) − a)/τ_a with lag; v >= 0.
    """
    ks, kv, ka = vc.K
    sub = int(round(dt / h))
    g, v, a = gap0, float(leader[0] if v0 is None else v0), float(a0)
    speeds, accels = [v], [float(a0)]
    for k in range(len(leader) - 1):
        vl0, al = float(leader[k]), (float(leader[k + 1]) - float(leader[k])) / dt
        for j in range(sub):
            vl = vl0 + al * j * h
            s = ks * (g - vc.tau * v - vc.delta) + kv * (vl - v)
            if vc.actuator_lag > 0:
                a += h * (min(max(s + ka * a, vc.a_min), vc.a_max) - a) / vc.actuator_lag
            else:
                a = min(max(s / (1 - ka), vc.a_min), vc.a_max)
            acc = 0.0 if (v <= 0 and a < 0) else a
            g += h * (vl + al * h / 2 - v - acc * h / 2)
            v = max(v + h * acc, 0.0)
        speeds.append(v)
        accels.append(acc)
    return np.array(speeds), np.array(accels)


def run(vc, leader, gap0=None, **kw):
    traj = simulate(leader, [Follower("av", LinearACC(vc), initial_gap=gap0)], step_length=DT, verify_every=1, **kw)
    return traj


def sign_changes(a: np.ndarray, eps: float = 1e-3) -> int:
    s = np.sign(a[np.abs(a) > eps])
    return int(np.sum(s[1:] != s[:-1]))


@pytest.mark.parametrize("vc", [AGGRESSIVE, PASSIVE], ids=["aggressive", "passive"])
def test_paper_classes_match_1ms_reference(vc):
    leader = wave()
    traj = run(vc, leader)
    ref_v, ref_a = reference(vc, leader, DT, vc.equilibrium_gap(leader[0]))
    rmse = float(np.sqrt(np.mean((traj.speed[:, 0] - ref_v) ** 2)))
    assert rmse <= 0.02, rmse
    assert np.max(np.abs(traj.speed[:, 0] - ref_v)) < 0.02
    # the logged acceleration is the law's instantaneous one, not a finite difference
    assert np.sqrt(np.mean((traj.accel[:, 0] - ref_a) ** 2)) < 0.02


def naive_euler_accels(vc, leader, dt):
    """One explicit Euler step of the law per 0.1 s (what the engine must NOT do)."""
    ks, kv, ka = vc.K
    g, v, out = vc.equilibrium_gap(leader[0]), float(leader[0]), []
    for k in range(len(leader) - 1):
        a = min(max((ks * (g - vc.tau * v - vc.delta) + kv * (leader[k] - v)) / (1 - ka), vc.a_min), vc.a_max)
        g += dt * (leader[k] - v)
        v = max(v + dt * a, 0.0)
        out.append(a)
    return np.array(out)


def test_passive_acceleration_changes_sign_only_a_few_times():
    leader = wave()
    traj = run(PASSIVE, leader)
    assert sign_changes(traj.accel[:, 0]) <= 6
    assert traj.accel[:, 0].min() > PASSIVE.a_min and traj.accel[:, 0].max() < PASSIVE.a_max
    # the same count on a naive 0.1 s Euler update chatters between the limits
    naive = naive_euler_accels(PASSIVE, leader, DT)
    assert sign_changes(naive) > 50


def test_aggressive_tracks_its_leader():
    leader = wave()
    traj = run(AGGRESSIVE, leader)
    assert np.sqrt(np.mean((traj.speed[:, 0] - leader) ** 2)) <= 0.1
    # ... while the passive one lags behind it
    passive = run(PASSIVE, leader)
    assert np.sqrt(np.mean((passive.speed[:, 0] - leader) ** 2)) > 0.5


@pytest.mark.parametrize("vc,seconds", [(PASSIVE, 15.0), (ACC, 40.0),
                                        (dataclasses.replace(ACC, actuator_lag=0.3), 40.0)],
                         ids=["passive", "acc", "acc-lag"])
def test_gap_converges_to_equilibrium_on_cruise(vc, seconds):
    v0 = 15.0
    leader = np.full(int(seconds / DT), v0)
    eq = vc.equilibrium_gap(v0)
    traj = run(vc, leader, gap0=eq + 4.0)
    assert traj.gap[0, 0] == pytest.approx(eq + 4.0)
    assert abs(traj.gap[-1, 0] - eq) < 0.02, traj.gap[-1, 0]
    assert abs(traj.speed[-1, 0] - v0) < 0.01
    assert np.all(np.diff(np.abs(traj.gap[-20:, 0] - eq)) <= 1e-9)  # settling, not oscillating through


def test_saturating_follower_matches_reference():
    """Hard braking beyond a_min: the RK4 sub-step path, still within 0.02 m/s of the reference."""
    vc = dataclasses.replace(ACC, a_min=-2.0, a_max=1.0, K=(1.0, 2.0, -0.01))
    leader = wave(high=15.0, low=3.0, rate=4.0, cruise=2.0, hold=4.0, tail=8.0)
    traj = run(vc, leader)
    ref_v, _ = reference(vc, leader, DT, vc.equilibrium_gap(leader[0]))
    assert np.min(traj.accel[:, 0]) == pytest.approx(vc.a_min)
    assert np.max(traj.accel[:, 0]) == pytest.approx(vc.a_max)
    assert np.sqrt(np.mean((traj.speed[:, 0] - ref_v) ** 2)) <= 0.02


def test_actuator_lag_matches_reference():
    vc = dataclasses.replace(ACC, actuator_lag=0.4)
    leader = wave(rate=1.5)
    traj = run(vc, leader)
    ref_v, ref_a = reference(vc, leader, DT, vc.equilibrium_gap(leader[0]))
    assert np.sqrt(np.mean((traj.speed[:, 0] - ref_v) ** 2)) <= 0.02
    assert np.sqrt(np.mean((traj.accel[:, 0] - ref_a) ** 2)) <= 0.02


def test_initial_accel_starts_the_actuator_state():
    """Follower.initial_accel (a recording's a(0)) is the lagged law's actuator state at t = 0:
    real SUMO against the 1 ms reference started from the same a0, and clearly not the a0 = 0 run."""
    vc = dataclasses.replace(ACC, actuator_lag=0.6)
    leader = np.full(120, 15.0)
    gap0 = vc.equilibrium_gap(15.0)
    traj = simulate(leader, [Follower("av", LinearACC(vc), initial_gap=gap0, initial_accel=1.5)], step_length=DT,
                    verify_every=1)
    ref_v, ref_a = reference(vc, leader, DT, gap0, a0=1.5)
    assert traj.accel[0, 0] == 1.5
    assert np.sqrt(np.mean((traj.speed[:, 0] - ref_v) ** 2)) <= 0.02
    assert np.sqrt(np.mean((traj.accel[:, 0] - ref_a) ** 2)) <= 0.02
    assert traj.speed[10, 0] - 15.0 > 0.3  # from equilibrium with a0 = 0 it would stay at 15 m/s
    with pytest.raises(ValueError, match="'av': initial accel must be finite"):
        simulate(leader, [Follower("av", LinearACC(vc), initial_accel=float("nan"))], step_length=DT)


def test_follower_stops_behind_a_stopping_leader_without_reversing():
    leader = np.concatenate([np.linspace(10.0, 0.0, 51), np.zeros(150)])
    traj = run(PASSIVE, leader)
    assert traj.speed.min() >= 0.0
    assert traj.speed[-1, 0] < 0.02  # creeping up to d* = δ* with the slow pole (−0.41 1/s)
    assert traj.gap[-1, 0] == pytest.approx(PASSIVE.delta, abs=0.05)  # d* at v = 0
    ref_v, _ = reference(PASSIVE, leader, DT, PASSIVE.equilibrium_gap(10.0))
    assert np.sqrt(np.mean((traj.speed[:, 0] - ref_v) ** 2)) <= 0.02


def test_one_controller_drives_a_batch_like_separate_ones():
    """Batched evaluation: n followers in one call give the same speeds as n single calls."""
    rng = np.random.default_rng(0)
    n = 7
    st = FollowerState(time=0.0, gap=rng.uniform(5, 40, n), speed=rng.uniform(0, 20, n), accel=np.zeros(n),
                       leader_speed=rng.uniform(0, 20, n), leader_accel=rng.uniform(-3, 2, n))
    batch = LinearACC(PASSIVE)
    batch.reset(st)
    together = batch.command(st, DT)
    for i in range(n):
        one = FollowerState(time=0.0, **{f: getattr(st, f)[i:i + 1] for f in
                                         ("gap", "speed", "accel", "leader_speed", "leader_accel")})
        single = LinearACC(PASSIVE)
        single.reset(one)
        assert single.command(one, DT)[0] == pytest.approx(together[i], abs=1e-12)


def test_noise_is_seeded():
    vc = dataclasses.replace(ACC, noise_gap=0.2, noise_speed=0.05)
    leader = wave(cruise=1.0, hold=1.0, tail=1.0)
    a = simulate(leader, [Follower("av", LinearACC(vc, seed=4))], step_length=DT)
    b = simulate(leader, [Follower("av", LinearACC(vc, seed=4))], step_length=DT)
    c = simulate(leader, [Follower("av", LinearACC(vc, seed=5))], step_length=DT)
    clean = simulate(leader, [Follower("av", LinearACC(ACC))], step_length=DT)
    assert np.array_equal(a.speed, b.speed)
    assert not np.array_equal(a.speed, c.speed)
    assert 1e-4 < np.sqrt(np.mean((a.speed - clean.speed) ** 2)) < 0.5


@pytest.mark.parametrize("lag", [0.0, 0.3])
def test_saturating_followers_one_at_a_time_match_the_vector_integration(lag, monkeypatch):
    """_rk4 on floats (few saturating followers) against its numpy form (many): states that
    saturate both ways, stand still, have a stopped or braking leader, and carry a noise bias."""
    import sim.sumo.controllers as controllers

    ctrl = LinearACC(dataclasses.replace(ACC, actuator_lag=lag))
    d = ctrl._discretisation(0.1)
    k, n = d.n_state, 40
    rng = np.random.default_rng(5)
    z = np.zeros((k + 3, n))
    z[0], z[1], z[2] = rng.uniform(0.5, 40, n), rng.uniform(0, 25, n), rng.uniform(0, 25, n)
    z[2, ::3], z[1, ::4] = 0.0, 0.0
    if k == 4:
        z[3] = rng.uniform(ACC.a_min, ACC.a_max, n)
    z[k], z[k + 1], z[k + 2] = rng.uniform(-4, 2, n), 1.0, rng.normal(0, 0.2, n)
    monkeypatch.setattr(controllers, "SCALAR_RK4_MAX", 0)
    vector = ctrl._rk4(z, d.substeps, 0.1, k == 4)
    monkeypatch.setattr(controllers, "SCALAR_RK4_MAX", n)
    scalar = ctrl._rk4(z, d.substeps, 0.1, k == 4)
    assert (vector[0] == 0.0).any() and (np.abs(vector[1]) > 1.0).any()  # stops and hard braking/accelerating
    for got, want in zip(scalar, vector):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
