"""Federation on synthetic arrays: α weights, one vehicle = local, no raw data, personalization."""
from __future__ import annotations

import numpy as np
import pytest

from federated.federation.client import ClientSettings, Reply, VehicleClient
from federated.model.features import make_feature_spec
from federated.model.gp.gaussian_process import GPSpec
from federated.model.kinds.gp_driver import GPDriverModel
from federated.federation.inprocess import run_inprocess
from federated.federation.strategies.fedavg import FedAvg
from federated.federation.strategy import fedavg_weights
from federated.model.gp.training import SGDSettings

FS = make_feature_spec("paper")
SETTINGS = ClientSettings(local_steps=10, sgd=SGDSettings(lr=0.05, batch_size=32), personalization_steps=60, seed=5)


def _data(lo, hi, n, slope=1.0, seed=0):
    rng = np.random.default_rng(seed)
    x = np.linspace(lo, hi, n)[:, None]
    y = slope * x[:, 0] - 0.5 + 0.05 * rng.standard_normal(n)
    return FS.standardize_x(x), FS.standardize_y(y)


def _model(mean="linear"):
    return GPDriverModel(GPSpec(1, mean), FS)


def test_alpha_weights_are_counts_over_total():
    p = {"a": np.zeros(2)}
    replies = [Reply("v1", {"a": np.array([1.0, 0.0])}, 100), Reply("v2", {"a": np.array([4.0, 2.0])}, 300)]
    np.testing.assert_allclose(fedavg_weights(replies), [0.25, 0.75])
    agg = FedAvg(p, {"a": (-10, 10)}).aggregate(replies)
    np.testing.assert_allclose(agg["a"], [0.25 * 1 + 0.75 * 4, 0.75 * 2])


def test_one_vehicle_federation_equals_local_training():
    model = _model()
    client = VehicleClient("solo", model, *_data(5, 15, 150), SETTINGS)
    fed = run_inprocess([client], model.get_shared(), FedAvg(model.get_shared(), model.param_bounds()), 6, progress=False)
    local = client.train_local(6).get_shared()
    for k in local:
        np.testing.assert_allclose(fed.params[k], local[k], rtol=0, atol=1e-12)
    assert len(fed.history) == 6 and fed.history[0].replied == ["solo"]


def test_federation_averages_in_log_space_and_records_global_loss():
    model = _model()
    clients = [VehicleClient(f"v{i}", model, *_data(lo, hi, n, seed=i), SETTINGS) for i, (lo, hi, n) in enumerate([(5, 10, 80), (10, 15, 240)])]
    seen = []
    fed = run_inprocess(clients, model.get_shared(), FedAvg(model.get_shared(), model.param_bounds()), 3, progress=False,
                        on_round=lambda r, p: seen.append(p))
    # reproduce round 0 by hand: each client from θ0, average with α = N_v / ΣN
    replies = [c.fit(model.get_shared(), 0) for c in clients]
    for k in seen[0]:
        np.testing.assert_allclose(seen[0][k], 0.25 * replies[0].params[k] + 0.75 * replies[1].params[k], atol=1e-12)
    losses = [h.global_loss for h in fed.history]
    assert losses[-1] < losses[0]


def test_reply_holds_only_declared_parameters_and_does_not_alias_data():
    model = _model()
    z, t = _data(5, 15, 97)
    client = VehicleClient("v", model, z, t, SETTINGS)
    reply = client.fit(model.get_shared(), 0)
    template = model.get_shared()
    assert set(vars(reply)) == {"vehicle", "params", "num_examples", "metrics"}
    assert reply.num_examples == 97
    assert set(reply.params) == set(template)
    for name, value in reply.params.items():
        assert isinstance(value, np.ndarray) and value.shape == template[name].shape
        assert value.size < 97  # no array of the data's length leaves the vehicle
        assert not np.shares_memory(value, client.z) and not np.shares_memory(value, client.t)
    assert all(isinstance(v, float) for v in reply.metrics.values())
    before = {k: v.copy() for k, v in reply.params.items()}
    client.z[:] = 1e6  # mutate the vehicle's data after fit
    client.t[:] = -1e6
    for k in before:
        np.testing.assert_array_equal(reply.params[k], before[k])


def test_personalization_large_omega_returns_global_params():
    model = _model()
    client = VehicleClient("v", model, *_data(5, 15, 120), SETTINGS)
    theta_hat = model.get_shared()
    theta_hat["mean_weights"] = np.array([0.5, 0.2])
    theta_hat["log_lengthscale"] = np.array([1.0])
    stiff = VehicleClient("v", model, client.z, client.t, ClientSettings(**{**vars(SETTINGS), "omega": 1e6}))
    personal = stiff.personalize(theta_hat).get_shared()
    for k in theta_hat:
        np.testing.assert_allclose(personal[k], theta_hat[k], atol=5e-3)  # Adam jitters ~1e-3 around the pin
    loose = VehicleClient("v", model, client.z, client.t, ClientSettings(**{**vars(SETTINGS), "omega": 0.0}))
    moved = loose.personalize(theta_hat).get_shared()
    assert np.abs(moved["mean_weights"] - theta_hat["mean_weights"]).max() > 0.05


def test_personalization_zero_omega_approaches_local_optimum():
    # full-batch (b >= N) so the optimum is that of the local loss, reached from two starts
    settings = ClientSettings(local_steps=100, sgd=SGDSettings(lr=0.05, batch_size=256), personalization_steps=800, omega=0.0, seed=1)
    model = _model()
    z, t = _data(5, 15, 100, slope=0.8)
    client = VehicleClient("v", model, z, t, settings)
    local = client.train_local(8).get_shared()  # 800 steps from θ0
    theta_hat = model.get_shared()
    theta_hat["mean_weights"] = np.array([-1.0, 2.0])
    theta_hat["log_sigma_eps"] = np.array([0.5])
    personal = client.personalize(theta_hat).get_shared()
    for k in ("mean_weights", "log_sigma_eps"):
        np.testing.assert_allclose(personal[k], local[k], atol=0.05)
    assert abs(personal["mean_weights"][1] - theta_hat["mean_weights"][1]) > 0.5


def test_client_rejects_malformed_data():
    with pytest.raises(ValueError, match="vehicle bad"):
        VehicleClient("bad", _model(), np.zeros((3, 1)), np.zeros(4), SETTINGS)
