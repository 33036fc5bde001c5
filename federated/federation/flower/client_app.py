"""The drivefed ClientApp: one vehicle on one Flower node, wrapping :class:`VehicleClient`.

Which vehicle a node is comes from its node config: ``vehicle = "<name>"`` on a
deployed SuperNode (``flower-supernode --node-config 'vehicle="v1"'``), or, on the
simulation engine, ``partition-id`` indexing the run's fleet list. The node builds its
client with :func:`federated.federation.builders.make_client`, which reads only that vehicle's
datasets from ``$DRIVEFED_RESULTS/<experiment>/data`` (the node config may name another
``experiment`` file and ``results-dir`` on that machine).

Messages it answers (contents: :mod:`federated.federation.flower.records`):

- ``query.identify`` → its vehicle name, N_v and :func:`client_fingerprint` (so the
  ServerApp can refuse a node whose settings or data differ from the coordinator's);
- ``train`` (θ̂, round index, the strategy's instructions) → the run method's strategy's
  ``update`` on this vehicle (FedAvg: U local steps), θ_v, N_v;
- ``train.personalize`` (θ̂) → the personal method's personalization (Eq. 8), θ_personal.

Which model family and strategy: the run's ``method`` (a registry name), looked up in the
experiment config the node reads, its ``[plugins]`` modules imported (a user's family or
strategy runs on the node as the built-ins do). What a strategy keeps on the vehicle between
rounds (its client state) is stored in the node's own ``context.state``, one record per method;
a node that restarts loses its own state only. The client itself holds nothing between messages
(its minibatch seeds derive from seed, vehicle, round), so building it afresh for every message,
as a deployed SuperNode does (one ``flwr-clientapp`` process per message), gives the same replies
as keeping it; on the simulation engine a process keeps the clients it built (:data:`_CLIENTS`).
"""
from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
from dataclasses import asdict
from pathlib import Path

from flwr.app import ConfigRecord, Context, Error, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from federated.federation.client import Reply, VehicleClient
from federated.federation.flower.records import INFO, METRICS, NUM_EXAMPLES, PARAMS, ROUND, VEHICLE, params_from_record, params_record, reply_content
from federated.federation.flower.run_config import RunSpec

FINGERPRINT = "fingerprint"
CLIENT_ERROR = 2  # flwr ErrorCode.CLIENT_APP_RAISED_EXCEPTION
_CLIENTS: dict[tuple, VehicleClient] = {}
# (config path, mtime) -> its TrainSetup: the simulation engine hosts many virtual nodes in one process,
# and parsing a 1000-vehicle config (TOML) was most of each node's start-up (~70 of ~95 ms a node, measured)
_SETUPS: dict[tuple, object] = {}
log = logging.getLogger("federated.federation.flower")


def client_fingerprint(client: VehicleClient) -> str:
    """Digest of what makes two clients of a vehicle train alike: settings, model spec, N_v."""
    payload = client.model.to_payload()
    described = {
        "settings": asdict(client.settings),
        "spec": payload.get("spec"),
        "features": payload.get("features"),
        "kind": payload["kind"],
        "num_examples": client.num_examples,
    }
    return hashlib.sha256(json.dumps(described, sort_keys=True, default=str).encode()).hexdigest()[:16]


class NodeConfigError(ValueError):
    """A node's config does not say (validly) which vehicle it is."""


def vehicle_of(context: Context, spec: RunSpec) -> str:
    """The vehicle this node is (see the module docstring)."""
    node = context.node_config
    if "vehicle" in node:
        vehicle = str(node["vehicle"])
        if vehicle not in spec.vehicles:
            raise NodeConfigError(f"node config vehicle={vehicle!r} is not in this run's fleet {list(spec.vehicles)}")
        return vehicle
    if "partition-id" in node:
        index, count = int(node["partition-id"]), int(node.get("num-partitions", len(spec.vehicles)))
        if count != len(spec.vehicles) or not 0 <= index < count:
            raise NodeConfigError(
                f"simulation node partition-id={index} of num-partitions={count}, but the fleet has "
                f"{len(spec.vehicles)} vehicles (run with num-supernodes = {len(spec.vehicles)})"
            )
        return spec.vehicles[index]
    raise NodeConfigError("node config names no vehicle: start the SuperNode with --node-config 'vehicle=\"<name>\"'")


def node_client(context: Context) -> VehicleClient:
    """This node's :class:`VehicleClient` (built once per process and run setting)."""
    import torch

    from federated.federation.builders import make_client

    spec = RunSpec.from_run_config(context.run_config)
    vehicle = vehicle_of(context, spec)
    experiment = str(context.node_config.get("experiment", spec.experiment))
    results_dir = str(context.node_config.get("results-dir", "")) or None
    path = Path(experiment)
    try:
        stamp = path.stat().st_mtime_ns
    except OSError as exc:
        raise NodeConfigError(f"vehicle {vehicle}: experiment config {experiment} unreadable on this node: {exc}") from None
    key = (str(path.resolve()), stamp, vehicle, spec.method, results_dir or os.environ.get("DRIVEFED_RESULTS", ""))
    if key not in _CLIENTS:
        from federated.config import load_setup

        torch.set_num_threads(1)  # as the pipeline: small Cholesky steps, deterministic
        setup_key = key[:2]
        if setup_key not in _SETUPS:
            _SETUPS[setup_key] = load_setup(path)
        _CLIENTS[key] = make_client(path, vehicle, spec.method, results_root=Path(results_dir) if results_dir else None,
                                    setup=_SETUPS[setup_key])
    return _CLIENTS[key]


def node_setup(context: Context):
    """The experiment setup this node's client was built from (:func:`node_client` first)."""
    path = Path(str(context.node_config.get("experiment", RunSpec.from_run_config(context.run_config).experiment)))
    return _SETUPS[(str(path.resolve()), path.stat().st_mtime_ns)]


STATE = "state."  # context.state record of a method's client state: "state.<method>"


def load_state(context: Context, method: str, vehicle: str) -> dict:
    """{vehicle: {name: array}}: what the method's strategy left on this node (empty at the first round)."""
    record = context.state.get(STATE + method) if hasattr(context.state, "get") else None
    return {vehicle: params_from_record(record)} if record is not None else {}


def store_state(context: Context, method: str, vehicle: str, states: dict) -> None:
    """Keep the strategy's state of this vehicle in the node's ``context.state`` for its next round."""
    if states.get(vehicle):
        context.state[STATE + method] = params_record(states[vehicle])


def error_replies(handler):
    """Answer an exception with an error reply ``"<Type>: <message>"`` (logged on the node).

    Flower would also turn it into an error reply, but with its own wrapping (a Ray
    traceback on the simulation engine); this keeps the reason the same on every runtime.
    """

    @functools.wraps(handler)
    def wrapper(msg: Message, context: Context) -> Message:
        try:
            return handler(msg, context)
        except Exception as exc:  # every failure goes back to the ServerApp, which decides
            log.exception("%s failed", handler.__name__)
            try:
                who = f"vehicle {vehicle_of(context, RunSpec.from_run_config(context.run_config))}: "
            except Exception:  # noqa: BLE001 (the node may not even know which vehicle it is)
                who = ""
            return Message(Error(code=CLIENT_ERROR, reason=f"{who}{type(exc).__name__}: {exc}"), reply_to=msg)

    return wrapper


app = ClientApp()


@app.query("identify")
@error_replies
def identify(msg: Message, context: Context) -> Message:
    client = node_client(context)
    content = RecordDict({
        METRICS: MetricRecord({NUM_EXAMPLES: client.num_examples}),
        INFO: ConfigRecord({VEHICLE: client.vehicle, FINGERPRINT: client_fingerprint(client)}),
    })
    return Message(content, reply_to=msg)


@app.train()
@error_replies
def train(msg: Message, context: Context) -> Message:
    from dataclasses import replace

    from federated.federation.builders import make_strategy

    client = node_client(context)
    setup = node_setup(context)
    method = RunSpec.from_run_config(context.run_config).method
    info = dict(msg.content[INFO].items())
    round_index = int(info.pop(ROUND))
    strategy = make_strategy(client.model, replace(setup.fed, dp=None), spec=setup.method(method))  # the vehicle's side
    states = load_state(context, method, client.vehicle)
    outcomes, states = strategy.update([client], params_from_record(msg.content[PARAMS]), round_index, info, states)
    if isinstance(outcomes[0], Exception):
        raise outcomes[0]
    store_state(context, method, client.vehicle, states)
    return Message(reply_content(outcomes[0]), reply_to=msg)


@app.train("personalize")
@error_replies
def personalize(msg: Message, context: Context) -> Message:
    from federated.federation.builders import make_personalization

    client = node_client(context)
    setup = node_setup(context)
    spec = RunSpec.from_run_config(context.run_config)
    personalization = make_personalization(setup, setup.method(spec.personal_method))
    params = params_from_record(msg.content[PARAMS])
    instructions, _ = personalization.configure([client], params)
    states = load_state(context, spec.method, client.vehicle)
    model = personalization.personalize([client], params, instructions, states)[0]
    reply = Reply(vehicle=client.vehicle, params=model.get_shared(), num_examples=client.num_examples)
    return Message(reply_content(reply), reply_to=msg)
