"""Flower message contents ↔ Reply, the run config, error reasons (no Flower run needed)."""
from __future__ import annotations

import tomllib

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord, ConfigRecord, MetricRecord, RecordDict

from federated.federation.client import Reply
from federated.federation.flower.records import (
    INFO,
    METRICS,
    PARAMS,
    MalformedReply,
    content_summary,
    params_from_record,
    params_record,
    reply_content,
    reply_from_content,
)
from federated.federation.flower.run_config import RunConfigError, RunSpec
from federated.federation.flower.strategy import short_reason


def _reply() -> Reply:
    rng = np.random.default_rng(0)
    params = {"log_sigma_o": rng.normal(size=()), "log_lengthscale": rng.normal(size=(3,)), "mean_weights": rng.normal(size=(4,))}
    return Reply("a1", params, 197, {"train_loss": 0.123456789012345, "loss_at_global": -1.5})


def test_reply_survives_the_message_round_trip_bit_for_bit():
    reply = _reply()
    back = reply_from_content(reply_content(reply), "a1")
    assert back.vehicle == "a1" and back.num_examples == 197 and isinstance(back.num_examples, int)
    assert back.metrics == reply.metrics
    assert set(back.params) == set(reply.params)
    for name, value in reply.params.items():
        assert back.params[name].dtype == np.float64 and back.params[name].shape == np.shape(value)
        assert np.array_equal(back.params[name], value)


def test_params_record_copies_and_decodes_float64():
    params = {"w": np.arange(3, dtype=np.float32)}
    record = params_record(params)
    params["w"][0] = 99.0  # the record holds a copy
    decoded = params_from_record(record)
    assert decoded["w"].dtype == np.float64 and decoded["w"].tolist() == [0.0, 1.0, 2.0]


def _content_with(**changes) -> RecordDict:
    base = dict(reply_content(_reply()).items())
    base.update(changes)
    return RecordDict({k: v for k, v in base.items() if v is not None})


@pytest.mark.parametrize(
    ("content", "message"),
    [
        # a vehicle trying to ship its raw data alongside the parameters
        (lambda: _content_with(data=ArrayRecord({"speed": Array(np.linspace(0, 15, 197))})), "records"),
        (lambda: _content_with(info=ConfigRecord({"vehicle": "p1"})), "came from 'a1'"),
        (lambda: _content_with(info=ConfigRecord({"vehicle": "a1", "note": "x"})), "unexpected info keys"),
        (lambda: _content_with(metrics=MetricRecord({"train_loss": 1.0})), "num-examples"),
        (lambda: _content_with(metrics=MetricRecord({"num-examples": 3, "speeds": [1.0, 2.0]})), "only scalars"),
        (lambda: _content_with(metrics=ConfigRecord({"num-examples": 3})), "wrong kinds"),
        (lambda: _content_with(params=None), "records"),
    ],
)
def test_malformed_replies_are_refused_with_the_reason(content, message):
    with pytest.raises(MalformedReply, match=message):
        reply_from_content(content(), "a1")


def test_content_summary_describes_shapes_and_bytes_without_values():
    summary = content_summary(reply_content(_reply()))
    assert summary["records"][PARAMS]["shapes"] == {"log_lengthscale": [3], "log_sigma_o": [], "mean_weights": [4]}
    assert summary["records"][METRICS]["keys"] == ["loss_at_global", "num-examples", "train_loss"]
    assert summary["records"][INFO]["keys"] == ["vehicle"]
    assert 8 * 8 <= summary["bytes"] < 1024
    assert "0.1234" not in repr(summary)


def _spec(**changes) -> RunSpec:
    values = dict(
        experiment="/x/smoke.toml", method="federated_mean", vehicles=("a1", "p1"),
        initial_params={"a": np.array(0.1), "b": np.array([1 / 3, -2.5e-17])},
        bounds={"a": (-12.0, 12.0), "b": (float("-inf"), float("inf"))},
        min_replies=2, rounds=20, round_timeout=30.0, connect_timeout=60.0, poll_interval=0.1,
        fingerprints={"a1": "abc", "p1": "def"}, personalize=True, personal_method="personalized", result="/tmp/r.json", progress="",
    )
    values.update(changes)
    return RunSpec(**values)


def test_run_spec_round_trips_through_the_toml_flwr_reads():
    spec = _spec()
    back = RunSpec.from_run_config(tomllib.loads(spec.to_toml()))
    assert back.vehicles == spec.vehicles and back.bounds == spec.bounds and back.fingerprints == spec.fingerprints
    for name in spec.initial_params:
        assert np.array_equal(back.initial_params[name], spec.initial_params[name])  # exact floats
    assert (back.min_replies, back.rounds, back.round_timeout, back.personalize) == (2, 20, 30.0, True)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c.pop("rounds"), "lacks 'rounds'"),
        (lambda c: c.update({"rounds": "3"}), "'rounds' must be int"),
        (lambda c: c.update({"vehicles": '["a1", "a1"]'}), "distinct"),
        (lambda c: c.update({"bounds": "{not json"}), "'bounds' is not valid JSON"),
        (lambda c: c.update({"experiment": ""}), "'experiment' is empty"),
        (lambda c: c.update({"round-timeout": 0.0}), "out of range"),
    ],
)
def test_bad_run_config_names_the_key(edit, message):
    config = tomllib.loads(_spec().to_toml())
    edit(config)
    with pytest.raises(RunConfigError, match=message):
        RunSpec.from_run_config(config)


def test_error_reasons_lose_the_ray_wrapping():
    ray = ("<class 'ray.exceptions.RayTaskError(ClientAppException)'>:<'\x1b[36mray::ClientAppActor.run()\x1b[39m "
           "(pid=1)\n  File \"x.py\", line 1\n    raise\nflwr.clientapp.client_app.ClientAppException: \n"
           "Exception ClientAppException occurred. Message: sensor failure on a1'>")
    assert short_reason(ray) == "sensor failure on a1"
    assert short_reason("DataError: /d/a1__cruise.csv: dataset file missing") == "DataError: /d/a1__cruise.csv: dataset file missing"
    assert short_reason(None) == "no reason given"
    assert len(short_reason("x" * 1000)) == 300
