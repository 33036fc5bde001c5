"""The fleet quorum (``[federated] min_vehicles``, run config ``min-vehicles``) without a
Flower process: the ServerApp's counting rule on a fake grid, the run-config key, the
coordinator's checks and the config's model hash. The rule with real processes (a vehicle
whose key was never registered) is ``test_flower_tls.py::test_an_unenrolled_vehicle_*``.
"""
from __future__ import annotations

import logging
import time
import tomllib

import numpy as np
import pytest
from flwr.app import ConfigRecord, Message, MetricRecord, RecordDict
from flwr.server.superlink.linkstate.utils import create_message_error_unavailable_res_message
from flwr.supercore.task_identity import TaskIdentity

from federated.config import load_setup
from federated.federation.flower.client_app import FINGERPRINT
from federated.federation.flower.grid import PollingGrid
from federated.federation.flower.launch import FlowerError
from federated.federation.flower.records import INFO, METRICS, NUM_EXAMPLES, VEHICLE
from federated.federation.flower.run_config import RunConfigError, RunSpec
from federated.federation.flower.runner import check_quorum
from federated.federation.flower.server_app import FleetError, identify_fleet
from test_flower_runs import SMOKE


class FakeGrid:
    """A fake of Flower's Grid: it tests only identify_fleet's counting rule, not Flower.

    ``nodes`` maps node id → the vehicle its ClientApp claims and its fingerprint; every
    identify message is answered at once, as drivefed's ClientApp ``identify`` does.
    """

    def __init__(self, nodes: dict[int, tuple[str, str]]):
        self.nodes = nodes

    def get_node_ids(self):
        return list(self.nodes)

    def send_and_receive(self, messages, *, timeout=None):
        replies = []
        for msg in messages:
            vehicle, fingerprint = self.nodes[msg.metadata.dst_node_id]
            content = RecordDict({METRICS: MetricRecord({NUM_EXAMPLES: 10}),
                                  INFO: ConfigRecord({VEHICLE: vehicle, FINGERPRINT: fingerprint})})
            replies.append(Message(content, reply_to=msg))
        return replies


@pytest.fixture(autouse=True)
def server_identity(monkeypatch):
    """Messages take their run and sender from the ServerApp process's identity, which
    Flower sets when it starts a ServerApp; here there is none, so set one."""
    monkeypatch.setattr(TaskIdentity, "_run_id", 1)
    monkeypatch.setattr(TaskIdentity, "_node_id", 0)
    monkeypatch.setattr(TaskIdentity, "_task_id", 1)


def _spec(min_vehicles: int = 0, connect_timeout: float = 0.3) -> RunSpec:
    return RunSpec(
        experiment="/x/smoke.toml", method="federated", vehicles=("a1", "p1", "p2"), initial_params={"a": np.array(0.0)},
        bounds={"a": (-1.0, 1.0)}, min_replies=1, rounds=1, round_timeout=30.0, connect_timeout=connect_timeout,
        poll_interval=0.02, fingerprints={"a1": "fa1", "p1": "fp1", "p2": "fp2"}, personalize=True, personal_method="personalized", result="",
        progress="", min_vehicles=min_vehicles)


def test_the_whole_fleet_goes_ahead_without_waiting_for_the_deadline():
    started = time.monotonic()
    fleet = identify_fleet(FakeGrid({7: ("p1", "fp1"), 5: ("a1", "fa1"), 9: ("p2", "fp2")}), _spec(1, 30.0), [])
    assert list(fleet.items()) == [("a1", 5), ("p1", 7), ("p2", 9)]  # fleet order, not node order
    assert time.monotonic() - started < 5.0


class SlowStartGrid(FakeGrid):
    """Its nodes' ClientApps answer the first message ``start`` s after it is sent (started for it, on a
    busy machine): a wait shorter than that gets no reply."""

    def __init__(self, nodes: dict[int, tuple[str, str]], start: float):
        super().__init__(nodes)
        self.start = start

    def send_and_receive(self, messages, *, timeout=None):
        return super().send_and_receive(messages) if timeout is None or timeout >= self.start else []


def test_a_connected_node_has_the_round_timeout_to_identify_not_the_connect_deadline():
    """The connect deadline is how long to wait for vehicles that do not come; a node that is there may
    take as long to answer as any reply (its ClientApp starts for this first message): the longer of the two."""
    nodes = {5: ("a1", "fa1"), 7: ("p1", "fp1"), 9: ("p2", "fp2")}
    fleet = identify_fleet(SlowStartGrid(nodes, start=5.0), _spec(connect_timeout=0.3), [])
    assert fleet == {"a1": 5, "p1": 7, "p2": 9}
    with pytest.raises(FleetError, match=r"nodes \[5, 7, 9\] did not identify within 30 s;"):
        identify_fleet(SlowStartGrid(nodes, start=60.0), _spec(connect_timeout=0.3), [])


class SuperLinkAnswersFor(FakeGrid):
    """The inner grid of a :class:`PollingGrid`: its nodes answer, but for the ``dead`` ones the SuperLink
    answers in their place, as Flower's link state does once a node's heartbeats stop."""

    def __init__(self, nodes: dict[int, tuple[str, str]], dead: set[int]):
        super().__init__(nodes)
        self.dead, self.pushed = dead, {}

    def push_messages(self, messages):
        ids = []
        for msg in messages:
            msg.metadata.__dict__["_message_id"] = msg.object_id  # as Flower's grid does
            self.pushed[msg.metadata.message_id] = msg
            ids.append(msg.metadata.message_id)
        return ids

    def pull_messages(self, message_ids):
        out = []
        for message_id in message_ids:
            msg = self.pushed[message_id]
            if msg.metadata.dst_node_id in self.dead:
                out.append(create_message_error_unavailable_res_message(msg.metadata, "node_unavail"))
            else:
                out.extend(FakeGrid.send_and_receive(self, [msg]))
        return out


def test_a_node_the_superlink_declares_unavailable_is_named_with_the_superlinks_reason():
    """The SuperLink's error reply has the SuperLink as its sender; it is the dead node's answer."""
    inner = SuperLinkAnswersFor({5: ("a1", "fa1"), 7: ("p1", "fp1"), 9: ("p2", "fp2")}, dead={7})
    with pytest.raises(FleetError, match=r"node 7 failed to identify: Error: Node Unavailable") as info:
        identify_fleet(PollingGrid(inner, poll_interval=0.0), _spec(connect_timeout=0.3), [])
    assert "did not identify" not in str(info.value)


def test_by_default_an_absent_vehicle_fails_the_run_naming_it():
    with pytest.raises(FleetError, match=r"2 of 3 vehicles identified within 0.3 s \(the whole fleet\): no node for \['p1'\]"):
        identify_fleet(FakeGrid({5: ("a1", "fa1"), 9: ("p2", "fp2")}), _spec(), [])


def test_at_the_quorum_the_run_goes_on_with_the_present_and_warns(caplog):
    audit: list[dict] = []
    with caplog.at_level(logging.WARNING, logger="federated.federation.flower"):
        fleet = identify_fleet(FakeGrid({9: ("p2", "fp2"), 5: ("a1", "fa1")}), _spec(min_vehicles=2), audit)
    assert fleet == {"a1": 5, "p2": 9}
    assert sorted(a["from"] for a in audit) == ["a1", "p2"]  # each present node identified once
    warning = caplog.records[-1].getMessage()
    assert "no node for vehicles ['p1'] within 0.3 s" in warning
    assert "goes on with the 2 present ['a1', 'p2'] (min-vehicles = 2)" in warning


def test_below_the_quorum_the_run_fails_naming_the_absent():
    with pytest.raises(FleetError, match=r"1 of 3 vehicles identified within 0.3 s \(min-vehicles = 2\): "
                                         r"no node for \['p1', 'p2'\]"):
        identify_fleet(FakeGrid({5: ("a1", "fa1")}), _spec(min_vehicles=2), [])
    with pytest.raises(FleetError, match=r"0 of 3 vehicles .* no node for \['a1', 'p1', 'p2'\]"):
        identify_fleet(FakeGrid({}), _spec(min_vehicles=1), [])


@pytest.mark.parametrize(("nodes", "message"), [
    ({5: ("a1", "other")}, "vehicle a1's node trains with other settings or data than the coordinator's"),
    ({5: ("a1", "fa1"), 6: ("a1", "fa1")}, "vehicle a1 is on two nodes"),
    ({5: ("a1", "fa1"), 6: ("x9", "fa1")}, "node 6 is vehicle 'x9', not in the fleet"),
])
def test_the_quorum_forgives_absence_only_not_a_node_that_fails_the_checks(nodes, message):
    with pytest.raises(FleetError, match=message) as info:
        identify_fleet(FakeGrid(nodes), _spec(min_vehicles=1), [])
    assert "no node identified as ['p1', 'p2']" in str(info.value)


def test_min_vehicles_round_trips_through_the_run_config_and_defaults_to_all():
    spec = _spec(min_vehicles=2)
    config = tomllib.loads(spec.to_toml())
    assert config["min-vehicles"] == 2
    assert RunSpec.from_run_config(config).quorum == 2
    del config["min-vehicles"]  # a run config without the key (the app's default: 0)
    assert RunSpec.from_run_config(config).quorum == 3


@pytest.mark.parametrize("value", [-1, 4])
def test_bad_min_vehicles_in_the_run_config_names_the_key(value):
    config = tomllib.loads(_spec().to_toml())
    config["min-vehicles"] = value
    with pytest.raises(RunConfigError, match=rf"'min-vehicles' must be 0 \(every vehicle\) to 3, the fleet's size, got {value}"):
        RunSpec.from_run_config(config)


@pytest.mark.parametrize("value", [0, 4, True, 1.5])
def test_the_coordinator_refuses_a_quorum_outside_min_replies_to_the_fleet(value):
    check_quorum(None, 3, 1)
    check_quorum(2, 3, 2)
    with pytest.raises(FlowerError, match=rf"min_vehicles must be an integer from min_replies = 1 to the fleet's 3 vehicles, got {value!r}"):
        check_quorum(value, 3, 1)


def test_min_vehicles_is_a_config_key_that_leaves_the_model_hash_alone(tmp_path):
    """A quorum changes nothing when every vehicle takes part: the models stay valid for replay."""
    config = tmp_path / "smoke.toml"
    config.write_text(SMOKE.read_text() + "\n[federated]\nmin_vehicles = 1\n")
    with_quorum, plain = load_setup(config), load_setup(SMOKE)
    assert (with_quorum.fed.min_vehicles, plain.fed.min_vehicles) == (1, None)
    assert with_quorum.model_hash == plain.model_hash
