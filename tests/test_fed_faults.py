"""Fault rules of the in-process runner and reply validation (issue 5 item 5)."""
from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from federated.federation.client import ClientSettings, Reply, VehicleClient
from federated.model.features import make_feature_spec
from federated.model.gp.gaussian_process import GPSpec
from federated.model.kinds.gp_driver import GPDriverModel
from federated.federation.inprocess import DroppedOut, run_inprocess
from federated.federation.strategies.fedavg import FedAvg
from federated.federation.strategy import FederationError, check_reply
from federated.model.gp.training import SGDSettings

FS = make_feature_spec("paper")
SETTINGS = ClientSettings(local_steps=5, sgd=SGDSettings(batch_size=32), seed=2)
MODEL = GPDriverModel(GPSpec(1, "linear"), FS)


def _client(name, lo, hi, n=60):
    x = np.linspace(lo, hi, n)[:, None]
    return VehicleClient(name, MODEL, FS.standardize_x(x), FS.standardize_y(x[:, 0] - 0.5), SETTINGS)


class Faulty(VehicleClient):
    """A real vehicle client that misbehaves in the rounds listed in ``bad_rounds``."""

    def __init__(self, base: VehicleClient, mode: str, bad_rounds=(1,)):
        super().__init__(base.vehicle, base.model, base.z, base.t, base.settings)
        self.mode, self.bad_rounds = mode, set(bad_rounds)

    def fit(self, global_params, round_index):
        reply = super().fit(global_params, round_index)
        if round_index not in self.bad_rounds:
            return reply
        if self.mode == "error":
            raise RuntimeError("sensor bus failure")
        if self.mode == "dropout":
            raise DroppedOut("link lost")
        if self.mode == "slow":
            time.sleep(3.2)
            return reply
        if self.mode == "nan":
            return Reply(reply.vehicle, {**reply.params, "log_sigma_o": np.array([np.nan])}, reply.num_examples, reply.metrics)
        if self.mode == "inf":
            return Reply(reply.vehicle, {**reply.params, "mean_weights": np.array([np.inf, 0.0])}, reply.num_examples, reply.metrics)
        if self.mode == "wild":
            return Reply(reply.vehicle, {**reply.params, "log_lengthscale": np.array([80.0])}, reply.num_examples, reply.metrics)
        raise AssertionError(self.mode)


def _strategy(min_replies=1):
    return FedAvg(MODEL.get_shared(), MODEL.param_bounds(), min_replies=min_replies)


@pytest.mark.parametrize(
    "mode, bucket, reason",
    [
        ("error", "missing", "sensor bus failure"),
        ("dropout", "missing", "dropped out"),
        ("slow", "missing", "timed out"),
        ("nan", "rejected", "non-finite"),
        ("inf", "rejected", "non-finite"),
        ("wild", "rejected", "out of range"),
    ],
)
def test_faulty_vehicle_does_not_stop_the_round(mode, bucket, reason, caplog):
    good = [_client("v1", 5, 10), _client("v2", 10, 15, n=120)]
    bad = Faulty(_client("v3", 7, 12), mode)
    seen = {}
    with caplog.at_level(logging.WARNING, logger="federated.federation.inprocess"):
        # only the slow case needs a deadline; honest rounds take tens of ms, 100x below it
        timeout = 3.0 if mode == "slow" else None
        result = run_inprocess(good + [bad], MODEL.get_shared(), _strategy(min_replies=2), 3, round_timeout=timeout,
                               progress=False, on_round=lambda r, p: seen.__setitem__(r, p))
    record = result.history[1]
    assert record.replied == ["v1", "v2"]
    assert reason in getattr(record, bucket)["v3"]
    assert "vehicle v3" in caplog.text and "round 1" in caplog.text
    assert result.history[0].replied == ["v1", "v2", "v3"] and result.history[2].replied == ["v1", "v2", "v3"]
    # round 1 aggregated exactly the replies of v1 and v2 (α over their counts only)
    expected = _strategy().aggregate([c.fit(seen[0], 1) for c in good])
    for k in expected:
        np.testing.assert_allclose(seen[1][k], expected[k], rtol=0, atol=1e-12)
    assert all(np.all(np.isfinite(v)) for v in result.params.values())


def test_too_few_replies_is_a_clear_error():
    clients = [Faulty(_client("v1", 5, 10), "error", bad_rounds=(0,)), Faulty(_client("v2", 10, 15), "nan", bad_rounds=(0,))]
    with pytest.raises(FederationError) as info:
        run_inprocess(clients, MODEL.get_shared(), _strategy(min_replies=1), 2, progress=False)
    msg = str(info.value)
    assert "round 0" in msg and "min_replies = 1" in msg
    assert "v1 missing (error: RuntimeError: sensor bus failure)" in msg and "v2 rejected" in msg


def test_check_reply_rules():
    template, bounds = MODEL.get_shared(), MODEL.param_bounds()
    ok = Reply("v", MODEL.get_shared(), 10)
    assert check_reply(ok, template, bounds) is None
    assert "positive integer" in check_reply(Reply("v", ok.params, 0), template, bounds)
    assert "positive integer" in check_reply(Reply("v", ok.params, 2.5), template, bounds)
    assert "missing ['mean_weights']" in check_reply(Reply("v", {k: v for k, v in ok.params.items() if k != "mean_weights"}, 10), template, bounds)
    assert "unexpected ['data']" in check_reply(Reply("v", {**ok.params, "data": np.zeros(1)}, 10), template, bounds)
    assert "shape" in check_reply(Reply("v", {**ok.params, "mean_weights": np.zeros(5)}, 10), template, bounds)
    assert "out of range" in check_reply(Reply("v", {**ok.params, "mean_weights": np.array([0.0, -5e3])}, 10), template, bounds)
