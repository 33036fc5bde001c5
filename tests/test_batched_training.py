"""Fleet-batched Algorithm 2 against one vehicle at a time: the same minibatches, the same
parameters and losses but for rounding, the same errors naming the vehicle."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from sim.config.experiment import VehicleClass

from federated.federation.client import ClientSettings, VehicleClient, fit_many, personalize_many, train_local_many
from federated.federation.inprocess import run_inprocess
from federated.federation.strategies.fedavg import FedAvg
from federated.model.gp import batched_training
from federated.model.gp.batched_training import evaluation_losses, sgd_steps_batched
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.features import make_feature_spec
from federated.model.gp.gaussian_process import GPSpec, scaled_nll
from federated.model.kinds.physics_mean import LawMean
from federated.model.kinds.physics_model import LAW_INPUTS
from federated.model.gp.training import SGDSettings, evaluation_loss, minibatch_indices, minibatch_schedule, sgd_steps
from tests.numerics import assert_close

RTOL = 1e-10  # another order of the same float operations (batched BLAS, closed-form gradient)
FS = make_feature_spec("dynamic")
LAW = VehicleClass(name="CAR_A", K=(0.08, 0.4, 0.0), tau=1.2, delta=8.0, a_min=-6.0, a_max=4.0, actuator_lag=0.6)
SIZES = (20, 45, 300, 9000)  # one below the batch size, one above the full-permutation limit (rejection draws)


def _data(n: int, seed: int, dim: int = FS.dim) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, dim))
    return z, 0.4 * z[:, 0] - 0.3 * z[:, -1] + 0.1 * np.sin(3 * z[:, 0]) + 0.05 * rng.normal(size=n)


def _moved(model, seed: int):
    """The model at parameters away from θ₀ (so every vehicle starts elsewhere)."""
    rng = np.random.default_rng(100 + seed)
    model.set_shared({k: v + 0.2 * rng.normal(size=v.shape) for k, v in model.get_shared().items()})
    return model


@pytest.mark.parametrize("n, b, steps", [(60, 32, 7), (20, 32, 3), (1000, 128, 9), (9000, 128, 12),
                                         (200_000, 64, 5), (8200, 8000, 3), (9000, 128, 0)])
def test_schedule_equals_step_by_step_draws(n, b, steps):
    one, many = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    expected = [minibatch_indices(n, b, one) for _ in range(steps)]
    got = minibatch_schedule(n, b, steps, many)
    assert got.shape == (steps, min(b, n))
    for s, idx in enumerate(expected):
        assert torch.equal(got[s], idx), s


@pytest.mark.parametrize("mean", ["zero", "linear"])
@pytest.mark.parametrize("optimizer, omega", [("adam", 0.0), ("adam", 0.7), ("sgd", 0.7)])
def test_batched_equals_one_vehicle_at_a_time(mean, optimizer, omega):
    settings = SGDSettings(lr=0.05, batch_size=32, optimizer=optimizer)
    data = [_data(n, i) for i, n in enumerate(SIZES)]
    models = [_moved(GPDriverModel(GPSpec(FS.dim, mean), FS), i) for i in range(len(SIZES))]
    alone = copy.deepcopy(models)
    anchors = [_moved(GPDriverModel(GPSpec(FS.dim, mean), FS), 10 + i).get_shared() for i in range(len(SIZES))]
    seeds = [11, 12, 13, 14]
    steps = 12
    got = sgd_steps_batched(models, [z for z, _ in data], [t for _, t in data], steps, settings, seeds,
                            anchors=anchors, omega=omega)
    for i, (model, ref, (z, t)) in enumerate(zip(models, alone, data)):
        want = sgd_steps(ref, z, t, steps, settings, seeds[i], anchor=anchors[i], omega=omega)
        assert len(got[i]) == steps
        assert_close(got[i], want, rtol=RTOL, err_msg=f"losses of vehicle {i}")
        for k, v in ref.get_shared().items():
            assert_close(model.get_shared()[k], v, rtol=RTOL, err_msg=f"{k} of vehicle {i}")
    assert_close(evaluation_losses(models, [z for z, _ in data], [t for _, t in data], 256),
                 [evaluation_loss(m, z, t, 256) for m, (z, t) in zip(alone, data)], rtol=RTOL)


def test_mixed_models_are_grouped_and_each_trained_as_alone():
    """Mean kinds, input dimensions, a calibrated prior mean and one model of another kind in one call."""
    paper = make_feature_spec("paper")
    law_fs = make_feature_spec("dynamic", LAW_INPUTS)
    models = [GPDriverModel(GPSpec(FS.dim, "zero"), FS), GPDriverModel(GPSpec(1, "linear"), paper),
              GPDriverModel(GPSpec(FS.dim, "linear"), FS), GPDriverModel(GPSpec(law_fs.dim, "linear"), law_fs, law_prior=LawMean(law_fs, LAW, 0.1)),
              _Autograd(GPSpec(FS.dim, "zero"), FS)]
    data = [_data(80, 0), _data(50, 1, dim=1), _data(300, 2), _data(120, 3, dim=law_fs.dim), _data(90, 4)]
    alone = copy.deepcopy(models)
    settings = SGDSettings(lr=0.05, batch_size=64)
    got = sgd_steps_batched(models, [z for z, _ in data], [t for _, t in data], 8, settings, [1, 2, 3, 4, 5])
    for i, (ref, (z, t)) in enumerate(zip(alone, data)):
        assert_close(got[i], sgd_steps(ref, z, t, 8, settings, i + 1), rtol=RTOL, err_msg=f"model {i}")
        for k, v in ref.get_shared().items():
            assert_close(models[i].get_shared()[k], v, rtol=RTOL, err_msg=f"{k} of model {i}")


class _Autograd(GPDriverModel):
    """A GP the batched path does not know (no nll_targets): trained alone through its own loss."""

    nll_targets = None

    def loss(self, params, z, t):
        return scaled_nll(params, z, t)


def test_each_vehicle_draws_its_own_minibatches(monkeypatch):
    drawn = []
    real = batched_training.minibatch_schedule

    def recording(n, b, steps, gen):
        out = real(n, b, steps, gen)
        drawn.append((n, out))
        return out

    monkeypatch.setattr(batched_training, "minibatch_schedule", recording)
    data = [_data(n, i) for i, n in enumerate(SIZES)]
    models = [GPDriverModel(GPSpec(FS.dim, "linear"), FS) for _ in SIZES]
    seeds = [5, 6, 7, 8]
    sgd_steps_batched(models, [z for z, _ in data], [t for _, t in data], 6, SGDSettings(batch_size=32), seeds)
    assert sorted(n for n, _ in drawn) == sorted(SIZES)
    for n, got in drawn:
        gen = torch.Generator().manual_seed(seeds[SIZES.index(n)])
        assert all(torch.equal(got[s], minibatch_indices(n, min(32, n), gen)) for s in range(6))


def test_non_finite_loss_names_the_vehicle_and_updates_no_model():
    data = [_data(60, 0), _data(60, 1)]
    t_bad = data[1][1].copy()
    t_bad[:] = 1e200  # r² overflows: an infinite loss
    models = [GPDriverModel(GPSpec(FS.dim, "linear"), FS) for _ in data]
    before = [m.get_shared() for m in models]
    with pytest.raises(FloatingPointError, match="vehicle v2: non-finite training loss"):
        sgd_steps_batched(models, [data[0][0], data[1][0]], [data[0][1], t_bad], 3, SGDSettings(batch_size=32),
                          [0, 1], names=["v1", "v2"])
    for m, p in zip(models, before):
        for k in p:
            np.testing.assert_array_equal(m.get_shared()[k], p[k])
    nan = GPDriverModel(GPSpec(FS.dim, "zero"), FS)
    nan.set_shared({**nan.get_shared(), "log_sigma_o": np.array([np.nan])})
    with pytest.raises(torch.linalg.LinAlgError, match="vehicle v3: step 0: the kernel matrix is not positive-definite"):
        sgd_steps_batched([GPDriverModel(GPSpec(FS.dim, "zero"), FS), nan], [data[0][0]] * 2, [data[0][1]] * 2, 2,
                          SGDSettings(batch_size=32), [0, 1], names=["v1", "v3"])


SETTINGS = ClientSettings(local_steps=6, sgd=SGDSettings(lr=0.05, batch_size=32), personalization_steps=10,
                          omega=0.5, eval_cap=64, seed=3)


def _clients(mean: str = "linear") -> list[VehicleClient]:
    template = GPDriverModel(GPSpec(FS.dim, mean), FS)
    return [VehicleClient(f"v{i}", template, *_data(n, i), SETTINGS) for i, n in enumerate((20, 70, 400, 9000))]


def test_a_failing_vehicle_leaves_the_others_replies():
    clients = _clients()
    bad = clients[2]
    bad.t = bad.t.copy()
    bad.t[:] = 1e200
    start = clients[0].model.get_shared()
    out = fit_many(clients, start, 0)
    assert isinstance(out[2], FloatingPointError) and "vehicle v2" in str(out[2])
    for i in (0, 1, 3):
        alone = clients[i].fit(start, 0)
        assert out[i].vehicle == alone.vehicle and out[i].num_examples == alone.num_examples
        for k in alone.params:
            assert_close(out[i].params[k], alone.params[k], rtol=RTOL)
        assert_close([out[i].metrics[k] for k in sorted(alone.metrics)], [alone.metrics[k] for k in sorted(alone.metrics)],
                     rtol=RTOL)


@pytest.mark.parametrize("mean", ["zero", "linear"])
def test_inprocess_federation_batched_equals_per_client(mean):
    clients = _clients(mean)
    template = clients[0].model
    runs = {}
    for batched in (True, False):
        seen = []
        result = run_inprocess(clients, template.get_shared(), FedAvg(template.get_shared(), template.param_bounds()), 3,
                               progress=False, on_round=lambda r, p: seen.append(p), batched=batched)
        runs[batched] = (result, seen)
    (fast, fast_seen), (slow, slow_seen) = runs[True], runs[False]
    for a, b in zip(fast_seen, slow_seen):
        for k in b:
            assert_close(a[k], b[k], rtol=RTOL, err_msg=k)
    assert [h.replied for h in fast.history] == [h.replied for h in slow.history] == [[c.vehicle for c in clients]] * 3
    assert_close([h.global_loss for h in fast.history], [h.global_loss for h in slow.history], rtol=RTOL)
    # personalization and the local baseline of many vehicles: each as alone
    together = personalize_many(clients, fast.params)
    local = train_local_many(clients, 2)
    for c, p, m in zip(clients, together, local):
        for k, v in c.personalize(fast.params).get_shared().items():
            assert_close(p.get_shared()[k], v, rtol=RTOL, err_msg=f"personalized {k} of {c.vehicle}")
        for k, v in c.train_local(2).get_shared().items():
            assert_close(m.get_shared()[k], v, rtol=RTOL, err_msg=f"local {k} of {c.vehicle}")
        np.testing.assert_array_equal(p.cond_t, m.cond_t)
