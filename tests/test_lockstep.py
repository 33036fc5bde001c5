"""A car's methods stepped side by side (federated.model.gp.lockstep, gp.GPStack) give every member
what it gives alone, to rounding (a batched and a per-predictor matrix product may differ by an
ulp on another CPU): the batched GP evaluation, the mixed Lockstep (GP, physics-mean GP with and
without a GP term, calibrated law, another conditioning-set size) and the lockstep sampled
rollouts."""
from __future__ import annotations

import math

import numpy as np
import pytest

from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.features import training_pairs
from federated.model.gp.gaussian_process import GPPredictor, GPSpec, GPStack
from federated.model.gp.lockstep import Lockstep
from federated.model.kinds.physics_model import PhysicsDriverModel, one_step_residual
from federated.model.evaluation.sampled_rollout import lockstep_track_rollouts, sampled_track_rollouts
from tests.numerics import assert_close
from tests.test_recorded_uncertainty import DT, LAW, physics_gp, trajectory


def _gp(seed: int, n: int = 90, dim: int = 5, mean: bool = True) -> GPPredictor:
    rng = np.random.default_rng(seed)
    params = {"log_sigma_o": np.array([math.log(rng.uniform(0.5, 1.5))]),
              "log_lengthscale": np.log(rng.uniform(0.5, 2.0, dim)), "log_sigma_eps": np.array([math.log(0.1)])}
    if mean:
        params["mean_weights"] = rng.normal(0, 0.5, dim + 1)
    z = rng.uniform(-2, 2, (n, dim))
    return GPPredictor(params, z, np.sin(z[:, 0]) + 0.1 * rng.standard_normal(n))


@pytest.mark.parametrize("rows", [1, 2, 3, 4, 7, 40, 333])  # < 4: GPStack runs per predictor
def test_gp_stack_equals_each_predictor(rows):
    gps = [_gp(0), _gp(1, mean=False), _gp(2)]
    z = np.random.default_rng(rows).uniform(-3, 3, (3, rows, 5))
    z[1, 0] = 60.0  # a row far from the data: k* = 0, the variance clipped to σ_o² exactly
    for noise in (False, True):
        for (mean, var), gp, zi in zip(GPStack(gps).mean_and_variance(z, noise), gps, z):
            ref_mean, ref_var = gp.mean_and_variance(zi, noise)
            assert_close(mean, ref_mean)
            assert_close(var, ref_var)
    assert GPStack(gps).mean_and_variance(z, False)[1][1][0] == gps[1].cross.variance


def test_gp_stack_refuses_mixed_shapes_and_bad_inputs():
    with pytest.raises(ValueError, match="one shape"):
        GPStack([_gp(0), _gp(1, n=50)])
    with pytest.raises(ValueError, match="at least one"):
        GPStack([])
    with pytest.raises(ValueError, match=r"\(P, n, d\)"):
        GPStack([_gp(0), _gp(1)]).mean_and_variance(np.zeros((3, 4, 5)))


def _members() -> list:
    """Every kind a car's methods hold: physics-mean GPs (c_r 0.4 scaled, 0 epistemic, 0 scaled = law
    alone, a second one of the same size), a plain GP of another conditioning-set size, the calibrated law."""
    train = [trajectory(1), trajectory(2)]
    a, b = physics_gp(0.4, train), physics_gp(1.0, [trajectory(4), trajectory(5)])
    epistemic = physics_gp(0.0, train).with_residual_variance("epistemic")
    law_alone = physics_gp(0.0, train)
    plain = GPDriverModel(GPSpec(a.features.dim, "linear", cond_cap=64), a.features)
    x, y = training_pairs(a.features, trajectory(3), DT)
    plain.condition(a.features.standardize_x(x), a.features.standardize_y(y))
    law = PhysicsDriverModel(LAW, DT, residual_std=0.0)
    law.residual_std = float(np.std(one_step_residual(law, train)))
    return [a, epistemic, law, law_alone, plain, b]


def test_lockstep_gives_each_member_its_own_predictive():
    members = _members()
    x = np.concatenate([training_pairs(m.features, trajectory(6, rows=41), DT)[0] for m in members])
    lock = Lockstep(members)
    for noise in (True, False):
        mean, var = lock.predict_dist(x, noise)
        for i, (m, block) in enumerate(zip(members, np.split(x, len(members)))):
            ref_mean, ref_var = m.predict_dist(block, noise)
            assert_close(mean[i * 40:(i + 1) * 40], ref_mean)
            assert_close(var[i * 40:(i + 1) * 40], ref_var)
    assert len(lock._stacks) == 1 and len(next(iter(lock._stacks.values())).predictors) == 3  # a, epistemic, b


def test_lockstep_refuses_a_ragged_call_and_mixed_inputs():
    members = _members()
    with pytest.raises(ValueError, match="multiple of 6 rows"):
        Lockstep(members).predict_dist(np.zeros((7, members[0].features.dim)))
    other = GPDriverModel(GPSpec(2, "zero"), __import__("federated.model.features", fromlist=["x"]).make_feature_spec(
        "dynamic", ("gap", "dv")))
    with pytest.raises(ValueError, match="same inputs"):
        Lockstep([members[0], other])


def test_lockstep_rollouts_equal_each_members_own():
    members = [m for m in _members()]
    tracks = [trajectory(7, rows=80), trajectory(8, rows=55)]  # unequal lengths: the padded batch
    seeds, rhos = [11, 12, 13, 14, 15, 16], [0.0, 0.9, 0.5, 0.0, 0.3, 0.95]
    together = lockstep_track_rollouts(members, tracks, DT, 5, seeds, rhos)
    for m, s, r, bands in zip(members, seeds, rhos, together):
        alone = sampled_track_rollouts(m, tracks, DT, samples=5, seed=s, rho=r)
        for a, b in zip(alone, bands):
            assert_close(a.speeds, b.speeds)
            assert_close(a.low, b.low)
            assert_close(a.high, b.high)
    assert not np.array_equal(together[0][0].speeds, together[5][0].speeds)
    with pytest.raises(ValueError, match="as many seeds"):
        lockstep_track_rollouts(members, tracks, DT, 5, seeds[:2], rhos)


def test_lockstep_rollouts_group_members_that_read_other_inputs():
    from federated.model.features import make_feature_spec

    members = _members()[:2]
    other = make_feature_spec("dynamic", ("gap", "dv", "speed"))
    gp = GPDriverModel(GPSpec(other.dim, "zero", cond_cap=32), other)
    x, y = training_pairs(other, trajectory(3), DT)
    gp.condition(other.standardize_x(x), other.standardize_y(y))
    mixed = [members[0], gp, members[1]]
    tracks = [trajectory(7, rows=60)]
    together = lockstep_track_rollouts(mixed, tracks, DT, 5, [1, 2, 3], [0.5, 0.5, 0.5])
    for m, s, bands in zip(mixed, [1, 2, 3], together):
        assert_close(bands[0].speeds, sampled_track_rollouts(m, tracks, DT, 5, s, 0.5)[0].speeds)


def test_lockstep_mean_gives_each_member_its_own_predict():
    """Lockstep.predict (the mean rollouts' batched step): every kind of member, blocks of 1 and 40
    rows, and a member twice (the pooled model of every vehicle)."""
    members = _members()
    members = members + [members[0]]
    for rows in (1, 40):
        x = np.concatenate([training_pairs(m.features, trajectory(6, rows=rows + 1), DT)[0] for m in members])
        mean = Lockstep(members).predict(x)
        for i, (m, block) in enumerate(zip(members, np.split(x, len(members)))):
            assert_close(mean[i * rows:(i + 1) * rows], m.predict_dist(block, noise=False)[0])
    gps = [_gp(0), _gp(1, mean=False), _gp(2)]
    z = np.random.default_rng(3).uniform(-3, 3, (3, 2, 5))
    for got, gp, zi in zip(GPStack(gps).means(z), gps, z):
        assert_close(got, gp(zi))


def test_mean_rollouts_together_equal_each_alone():
    """predicted_speeds: every (model, trajectory) rolled out in one batch, unequal lengths padded,
    against each pair's own open-loop rollout."""
    from federated.model.evaluation.scoring import predicted_speed, predicted_speeds

    members = _members()
    pairs = [(m, trajectory(20 + i, rows=60 + 7 * i)) for i, m in enumerate(members)] + [(members[0], trajectory(30, rows=50))]
    together = predicted_speeds(pairs)
    for (model, traj), speed in zip(pairs, together):
        assert speed.shape == (traj.rows,)
        assert_close(speed, predicted_speed(model, traj))
    assert not np.allclose(together[0][:50], together[-1])
