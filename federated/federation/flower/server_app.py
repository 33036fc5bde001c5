"""The drivefed ServerApp: Algorithm 1 over Flower, then personalization on every node.

Steps (run config: :class:`federated.federation.flower.run_config.RunSpec`):

1. wait (≤ ``connect-timeout`` s) until the SuperLink has a node per vehicle (or the
   deadline passes), then ask each node who it is (``query.identify``); every node must
   answer (within the longer of ``connect-timeout`` and ``round-timeout``: its ClientApp
   starts for this first message, which takes long on a busy machine, and a round's replies
   may take the round's time), as a fleet vehicle no other node claims, with
   N_v ≥ 1 and the fingerprint the coordinator expects (same settings and data), else the
   run fails naming the vehicle.
   A vehicle with no node by the deadline is *absent*: the run fails naming the absent
   vehicles if fewer than ``min-vehicles`` identified (default: the whole fleet), else it
   goes on with the present ones (a warning names the absent);
2. ``rounds`` rounds through Flower's ``Strategy.start`` with :class:`FleetFedAvg`
   (our FedAvg and fault rules) over the present vehicles, each round's replies awaited
   ≤ ``round-timeout`` s;
3. if ``personalize``: each present node runs Eq. 8 from θ̂_S and returns θ_personal (a
   vehicle that fails here is logged and left out);
4. the result JSON (θ̂ after every round, the round records, θ_personal, the absent
   vehicles, the message audit, timings) is written atomically to ``result``; on a
   failure it holds ``error`` and the rounds completed so far, and the run fails.

The ServerApp never sees a dataset: it holds the experiment config, θ₀, the bounds and
the replies.
"""
from __future__ import annotations

import json
import logging
import sys
import time
import traceback

import numpy as np
from flwr.app import ConfigRecord, Context, Message, MessageType, RecordDict
from flwr.serverapp import Grid, ServerApp

from federated.federation.flower.client_app import FINGERPRINT
from federated.federation.flower.grid import PollingGrid, replying_node
from federated.federation.flower.launch import write_atomic
from federated.federation.flower.records import (
    INFO,
    METRICS,
    NUM_EXAMPLES,
    PARAMS,
    VEHICLE,
    MalformedReply,
    content_summary,
    params_record,
    reply_from_content,
)
from federated.federation.flower.run_config import RunSpec
from federated.federation.flower.strategy import FleetFedAvg, short_reason
from federated.federation.inprocess import RoundRecord
from federated.federation.privacy import Mechanism
from federated.federation.strategy import Strategy

log = logging.getLogger("federated.federation.flower")


class FleetError(RuntimeError):
    """The nodes connected to the SuperLink are not the configured fleet."""


def _setup_logging() -> None:
    root = logging.getLogger("federated")
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
        root.setLevel(logging.INFO)


def wait_for_nodes(grid: Grid, count: int, timeout: float, poll: float) -> list[int]:
    """Node ids as soon as ≥ ``count`` nodes are connected, else those connected after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        nodes = sorted(grid.get_node_ids())
        if len(nodes) >= count or time.monotonic() > deadline:
            return nodes
        time.sleep(poll)


def identify_fleet(grid: Grid, spec: RunSpec, audit: list[dict]) -> dict[str, int]:
    """``{vehicle: node_id}`` of the present vehicles in fleet order, from each node's
    ``query.identify`` reply; :class:`FleetError` for a node that fails the checks (step 1)
    or fewer than ``spec.quorum`` vehicles identified."""
    nodes = wait_for_nodes(grid, len(spec.vehicles), spec.connect_timeout, spec.poll_interval)
    answer_within = max(spec.connect_timeout, spec.round_timeout)  # s, a cap: the node is there
    messages = [Message(RecordDict({INFO: ConfigRecord({"phase": "identify"})}), dst_node_id=n,
                        message_type=f"{MessageType.QUERY}.identify", ttl=answer_within) for n in nodes]
    replies = list(grid.send_and_receive(messages, timeout=answer_within)) if messages else []
    found: dict[str, int] = {}
    problems: list[str] = []
    for msg in replies:
        node = replying_node(grid, msg)
        if msg.has_error():
            problems.append(f"node {node} failed to identify: {short_reason(msg.error.reason)}")
            continue
        info, metrics = msg.content[INFO], msg.content[METRICS]
        audit.append({"phase": "identify", "from": str(info.get(VEHICLE)), **content_summary(msg.content)})
        vehicle = str(info.get(VEHICLE))
        if vehicle in found:
            problems.append(f"vehicle {vehicle} is on two nodes ({found[vehicle]} and {node})")
            continue
        if vehicle not in spec.vehicles:
            problems.append(f"node {node} is vehicle {vehicle!r}, not in the fleet {list(spec.vehicles)}")
            continue
        if int(metrics.get(NUM_EXAMPLES, 0)) < 1:
            problems.append(f"vehicle {vehicle} has no training examples")
        expected = spec.fingerprints.get(vehicle)
        if expected and info.get(FINGERPRINT) != expected:
            problems.append(
                f"vehicle {vehicle}'s node trains with other settings or data than the coordinator's "
                f"(fingerprint {info.get(FINGERPRINT)} != {expected}): same experiment config and datasets?"
            )
        found[vehicle] = node
    answered = {replying_node(grid, msg) for msg in replies}
    silent = [n for n in nodes if n not in answered]
    if silent:
        problems.append(f"nodes {silent} did not identify within {answer_within:g} s")
    absent = [v for v in spec.vehicles if v not in found]
    if problems:
        if absent:
            problems.append(f"no node identified as {absent}")
        raise FleetError("; ".join(problems))
    if len(found) < spec.quorum:
        need = "the whole fleet" if spec.quorum == len(spec.vehicles) else f"min-vehicles = {spec.quorum}"
        raise FleetError(f"{len(found)} of {len(spec.vehicles)} vehicles identified within {spec.connect_timeout:g} s"
                         f" ({need}): no node for {absent}")
    if absent:
        present = [v for v in spec.vehicles if v in found]
        log.warning("no node for vehicles %s within %g s: the federation goes on with the %d present %s"
                    " (min-vehicles = %d)", absent, spec.connect_timeout, len(present), present, spec.quorum)
    return {v: found[v] for v in spec.vehicles if v in found}


def personalize_fleet(grid: Grid, fleet: dict[str, int], fedavg: Strategy, params, spec: RunSpec,
                      audit: list[dict]) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, str]]:
    """θ_personal of every vehicle (Eq. 8 from θ̂ on its node) and {vehicle: why not}."""
    record = params_record(params)
    messages = []
    for vehicle, node in fleet.items():
        content = RecordDict({PARAMS: record})
        audit.append({"phase": "personalize", "to": vehicle, **content_summary(content)})
        messages.append(Message(content, dst_node_id=node, message_type=f"{MessageType.TRAIN}.personalize",
                                ttl=spec.round_timeout))
    by_node = {replying_node(grid, m): m for m in grid.send_and_receive(messages, timeout=spec.round_timeout)}
    personal: dict[str, dict[str, np.ndarray]] = {}
    failed: dict[str, str] = {}
    for vehicle, node in fleet.items():
        msg = by_node.get(node)
        if msg is None:
            failed[vehicle] = f"no reply within {spec.round_timeout:g} s"
        elif msg.has_error():
            failed[vehicle] = f"error: {short_reason(msg.error.reason)}"
        else:
            audit.append({"phase": "personalize", "from": vehicle, **content_summary(msg.content)})
            try:
                reply = reply_from_content(msg.content, vehicle)
            except MalformedReply as exc:
                failed[vehicle] = f"malformed reply: {exc}"
                continue
            why = fedavg.check(reply)
            if why is None:
                personal[vehicle] = reply.params
            else:
                failed[vehicle] = f"rejected: {why}"
    for vehicle, why in failed.items():
        log.warning("personalization: vehicle %s left out: %s", vehicle, why)
    return personal, failed


def _jsonable_params(params: dict[str, np.ndarray]) -> dict[str, list]:
    return {k: np.asarray(v, dtype=np.float64).tolist() for k, v in params.items()}


def run_federation(grid: Grid, spec: RunSpec) -> dict:
    """Steps 1-3 of the module docstring; returns the result record (step 4's content)."""
    started = time.monotonic()
    grid = PollingGrid(grid, spec.poll_interval, spec.in_flight)
    audit: list[dict] = []
    result: dict = {"rounds": [], "round_params": [], "vehicles": list(spec.vehicles), "audit": audit}
    try:
        fedavg = run_strategy(spec)
        fleet = identify_fleet(grid, spec, audit)
        result["fleet"] = {v: int(n) for v, n in fleet.items()}
        result["absent"] = [v for v in spec.vehicles if v not in fleet]
        result["seconds_connect"] = time.monotonic() - started

        def on_round(record: RoundRecord, params) -> None:
            result["rounds"].append(record.to_dict())
            result["round_params"].append(_jsonable_params(params))
            if spec.progress:
                write_atomic(spec.progress, json.dumps({"round": record.round + 1, "rounds": spec.rounds,
                                                        "global_loss": record.global_loss}))

        strategy = FleetFedAvg(fedavg, fleet, spec.round_timeout, on_round=on_round, audit=audit)
        rounds_started = time.monotonic()
        strategy.start(grid, params_record(spec.initial_params), num_rounds=spec.rounds, timeout=spec.round_timeout)
        result["seconds_rounds"] = time.monotonic() - rounds_started
        final = strategy.round_params[-1]  # every round aggregated (else FederationError)
        result["params"] = _jsonable_params(final)
        if spec.personalize:
            personal, failed = personalize_fleet(grid, fleet, fedavg, final, spec, audit)
            result["personalized"] = {v: _jsonable_params(p) for v, p in personal.items()}
            result["personalize_failed"] = failed
        result["seconds_total"] = time.monotonic() - started
        return result
    except Exception as exc:
        result["error"] = f"{type(exc).__name__}: {exc}"
        result["error_type"] = type(exc).__name__
        result["traceback"] = traceback.format_exc()
        raise
    finally:
        if spec.result:
            write_atomic(spec.result, json.dumps(result))


def run_strategy(spec: RunSpec) -> Strategy:
    """The strategy of the run's method, from the experiment config (its ``[plugins]`` loaded, so a user's strategy
    aggregates here as in-process) over the run's θ₀ and bounds, private with the run's DP mechanism."""
    from federated.config import load_setup
    from federated.federation.builders import strategy_of

    setup = load_setup(spec.experiment)
    return strategy_of(setup.method(spec.method), spec.initial_params, spec.bounds, spec.min_replies,
                       Mechanism.from_json(spec.dp))


app = ServerApp()


@app.main()
def main(grid: Grid, context: Context) -> None:
    _setup_logging()
    spec = RunSpec.from_run_config(context.run_config)
    run_federation(grid, spec)
