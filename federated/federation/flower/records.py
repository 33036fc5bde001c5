"""What travels in a Flower message, and how it maps to :class:`federated.federation.client.Reply`.

A message's content is a ``RecordDict`` with at most three records:

- ``"params"``: an ``ArrayRecord`` of the shared parameters (float64, the names and
  shapes the model declares), server → vehicle (θ̂) and vehicle → server (θ_v);
- ``"metrics"``: a ``MetricRecord`` of scalars; in a reply it holds ``"num-examples"``
  (N_v, Flower's weighting convention, so α_v = N_v / ΣN) and the client's metrics;
- ``"info"``: a ``ConfigRecord`` of short strings/scalars (the vehicle's name, the
  round index, the phase).

Nothing else is accepted: :func:`reply_from_content` refuses extra records and
non-scalar metrics, so a vehicle cannot ship data through the server's strategy, and
:func:`content_summary` describes a message (names, shapes, bytes) for the audit the
ServerApp keeps of everything it received.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from flwr.app import Array, ArrayRecord, ConfigRecord, MetricRecord, RecordDict

from federated.federation.client import Reply

PARAMS = "params"
METRICS = "metrics"
INFO = "info"
NUM_EXAMPLES = "num-examples"
VEHICLE = "vehicle"
ROUND = "round-index"


def params_record(params: Mapping[str, np.ndarray]) -> ArrayRecord:
    """An ``ArrayRecord`` holding float64 copies of ``params`` (sorted by name)."""
    return ArrayRecord({name: Array(np.array(params[name], dtype=np.float64, copy=True)) for name in sorted(params)})


def params_from_record(record: ArrayRecord) -> dict[str, np.ndarray]:
    """The parameter dict an ``ArrayRecord`` carries (float64 numpy arrays)."""
    return {name: np.asarray(array.numpy(), dtype=np.float64) for name, array in record.items()}


def reply_content(reply: Reply) -> RecordDict:
    """A vehicle's reply as message content: parameters, N_v and metrics, its name."""
    metrics = MetricRecord({NUM_EXAMPLES: int(reply.num_examples), **{k: float(v) for k, v in reply.metrics.items()}})
    return RecordDict({PARAMS: params_record(reply.params), METRICS: metrics, INFO: ConfigRecord({VEHICLE: reply.vehicle})})


class MalformedReply(ValueError):
    """A reply message whose records are not the ones :func:`reply_content` writes."""


def reply_from_content(content: RecordDict, vehicle: str) -> Reply:
    """Decode a reply from ``vehicle``'s node; :class:`MalformedReply` says what is wrong.

    Checks the structure only (records, types, the sender's name); whether the values
    are acceptable is :func:`federated.federation.strategy.check_reply`'s decision.
    """
    names = set(content.keys())
    if names != {PARAMS, METRICS, INFO}:
        raise MalformedReply(f"records {sorted(names)}, expected {sorted([PARAMS, METRICS, INFO])}")
    arrays, metrics, info = content[PARAMS], content[METRICS], content[INFO]
    if not isinstance(arrays, ArrayRecord) or not isinstance(metrics, MetricRecord) or not isinstance(info, ConfigRecord):
        raise MalformedReply("records of the wrong kinds (need ArrayRecord, MetricRecord, ConfigRecord)")
    if info.get(VEHICLE) != vehicle:
        raise MalformedReply(f"reply names vehicle {info.get(VEHICLE)!r}, but came from {vehicle!r}'s node")
    if set(info.keys()) != {VEHICLE}:
        raise MalformedReply(f"unexpected info keys {sorted(set(info.keys()) - {VEHICLE})}")
    if NUM_EXAMPLES not in metrics:
        raise MalformedReply(f"metrics lack {NUM_EXAMPLES!r}")
    values = dict(metrics.items())
    for key, value in values.items():
        if isinstance(value, list):
            raise MalformedReply(f"metric {key!r} is a list; only scalars are accepted")
    num_examples = values.pop(NUM_EXAMPLES)
    return Reply(
        vehicle=vehicle,
        params=params_from_record(arrays),
        num_examples=num_examples,  # check_reply rejects anything but a positive int
        metrics={k: float(v) for k, v in values.items()},
    )


def content_summary(content: RecordDict) -> dict:
    """Names, kinds, array shapes and byte size of a message's content (no values)."""
    summary: dict = {"records": {}, "bytes": 0}
    for name, record in content.items():
        if isinstance(record, ArrayRecord):
            shapes = {k: list(a.shape) for k, a in record.items()}
            nbytes = sum(len(a.data) for a in record.values())
            summary["records"][name] = {"kind": "array", "shapes": shapes}
        elif isinstance(record, MetricRecord):
            lengths = {k: (len(v) if isinstance(v, list) else 0) for k, v in record.items()}
            nbytes = 8 * sum(max(1, n) for n in lengths.values())
            summary["records"][name] = {"kind": "metric", "keys": sorted(record.keys()), "list_lengths": lengths}
        else:
            values = dict(record.items())
            nbytes = sum(len(v) if isinstance(v, (str, bytes)) else 8 for v in values.values())
            summary["records"][name] = {"kind": type(record).__name__, "keys": sorted(values)}
        summary["bytes"] += nbytes
    return summary
