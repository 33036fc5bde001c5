"""The run configuration of the drivefed Flower App: what the coordinator hands the run.

Flower passes it to the ServerApp and every ClientApp as ``context.run_config`` (keys
declared with defaults in ``federated/flower/app/pyproject.toml``, overridden per run
with ``flwr run --run-config FILE.toml``). Structured values (the fleet, θ₀, bounds)
travel as JSON strings: Flower's run-config values are scalars. Floats survive exactly
(``json`` writes ``repr``, the shortest round-tripping form).
"""
from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


class RunConfigError(ValueError):
    """The run config lacks a key or holds a value of the wrong kind."""


@dataclass(frozen=True)
class RunSpec:
    """Everything one Flower run of Algorithm 1 needs (units: seconds).

    ``experiment`` is the experiment TOML on the SuperLink's machine (nodes may name
    their own copy in their node config; its ``[plugins]`` modules load on every node);
    ``method`` the registry name of the method whose federation this is (its family makes
    each node's client, its strategy the rounds: ``federated``, ``federated_mean``, a user's);
    ``personal_method`` the method whose personalization each node runs after the rounds
    when ``personalize`` (e.g. ``personalized``); ``vehicles`` the fleet in
    aggregation order; ``fingerprints`` {vehicle: digest of its client settings and model}
    that each node must match; ``result``/``progress`` files the ServerApp writes;
    ``min_vehicles`` the quorum: how many vehicles must have identified by the connect
    deadline for the run to go on without the others (0 = every vehicle, :attr:`quorum`).
    """

    experiment: str
    method: str
    vehicles: tuple[str, ...]
    initial_params: dict[str, np.ndarray]
    bounds: dict[str, tuple[float, float]]
    min_replies: int
    rounds: int
    round_timeout: float
    connect_timeout: float
    poll_interval: float
    fingerprints: dict[str, str]
    personalize: bool
    result: str
    progress: str
    dp: str = ""  # federated.federation.privacy.Mechanism as JSON; "" = no differential privacy
    min_vehicles: int = 0  # 0 = the whole fleet
    in_flight: int = 0  # messages the ServerApp keeps pushed and unanswered (federated.federation.flower.grid); 0 = all
    personal_method: str = ""  # the method whose personalization the nodes run (with personalize)

    @property
    def quorum(self) -> int:
        """The vehicles a run needs at the connect deadline (``min_vehicles``, 0 = all)."""
        return self.min_vehicles or len(self.vehicles)

    def to_toml(self) -> str:
        """The ``--run-config`` file (TOML; strings escaped as JSON, which TOML accepts)."""
        values = {
            "experiment": self.experiment,
            "method": self.method,
            "vehicles": json.dumps(list(self.vehicles)),
            "initial-params": json.dumps({k: np.asarray(v, dtype=np.float64).tolist() for k, v in self.initial_params.items()}),
            "bounds": json.dumps({k: [float(lo), float(hi)] for k, (lo, hi) in self.bounds.items()}),
            "min-replies": int(self.min_replies),
            "rounds": int(self.rounds),
            "round-timeout": float(self.round_timeout),
            "connect-timeout": float(self.connect_timeout),
            "poll-interval": float(self.poll_interval),
            "fingerprints": json.dumps(self.fingerprints, sort_keys=True),
            "personalize": bool(self.personalize),
            "result": self.result,
            "progress": self.progress,
            "dp": self.dp,
            "min-vehicles": int(self.min_vehicles),
            "in-flight": int(self.in_flight),
            "personal-method": self.personal_method,
        }
        lines = []
        for key, value in values.items():
            if isinstance(value, bool):
                text = "true" if value else "false"
            elif isinstance(value, (int, float)):
                text = repr(value)
            else:
                text = json.dumps(value)
            lines.append(f"{key} = {text}")
        return "\n".join(lines) + "\n"

    @classmethod
    def from_run_config(cls, config: Mapping) -> "RunSpec":
        """Parse ``context.run_config``; :class:`RunConfigError` names the bad key."""

        def get(key: str, kind):
            if key not in config:
                raise RunConfigError(f"run config lacks {key!r}")
            value = config[key]
            if kind is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
                raise RunConfigError(f"run config {key!r} must be {kind.__name__}, got {value!r}")
            return value

        def get_json(key: str):
            try:
                return json.loads(get(key, str))
            except json.JSONDecodeError as exc:
                raise RunConfigError(f"run config {key!r} is not valid JSON: {exc}") from None

        vehicles = get_json("vehicles")
        if not isinstance(vehicles, list) or not vehicles or len(set(vehicles)) != len(vehicles):
            raise RunConfigError(f"run config 'vehicles' must be a non-empty list of distinct names, got {vehicles!r}")
        spec = cls(
            experiment=get("experiment", str),
            method=get("method", str),
            vehicles=tuple(str(v) for v in vehicles),
            initial_params={k: np.asarray(v, dtype=np.float64) for k, v in get_json("initial-params").items()},
            bounds={k: (float(v[0]), float(v[1])) for k, v in get_json("bounds").items()},
            min_replies=get("min-replies", int),
            rounds=get("rounds", int),
            round_timeout=get("round-timeout", float),
            connect_timeout=get("connect-timeout", float),
            poll_interval=get("poll-interval", float),
            fingerprints={str(k): str(v) for k, v in get_json("fingerprints").items()},
            personalize=get("personalize", bool),
            result=get("result", str),
            progress=get("progress", str),
            dp=get("dp", str) if "dp" in config else "",
            min_vehicles=get("min-vehicles", int) if "min-vehicles" in config else 0,
            in_flight=get("in-flight", int) if "in-flight" in config else 0,
            personal_method=get("personal-method", str) if "personal-method" in config else "",
        )
        if not spec.experiment:
            raise RunConfigError("run config 'experiment' is empty: name the experiment TOML")
        if spec.personalize and not spec.personal_method:
            raise RunConfigError("run config 'personalize' is true but 'personal-method' names no method")
        if spec.rounds < 1 or spec.min_replies < 1 or spec.round_timeout <= 0 or spec.poll_interval <= 0:
            raise RunConfigError(f"run config out of range: {asdict(spec) | {'initial_params': '...'}}")
        if spec.in_flight < 0:
            raise RunConfigError(f"run config 'in-flight' must be >= 0 (0 = every message at once), got {spec.in_flight}")
        if not 0 <= spec.min_vehicles <= len(spec.vehicles):
            raise RunConfigError(f"run config 'min-vehicles' must be 0 (every vehicle) to {len(spec.vehicles)},"
                                 f" the fleet's size, got {spec.min_vehicles}")
        if set(spec.bounds) != set(spec.initial_params):
            raise RunConfigError("run config 'bounds' and 'initial-params' name different parameters")
        return spec

    def write(self, path: Path) -> Path:
        from federated.federation.flower.launch import write_atomic

        write_atomic(Path(path), self.to_toml())
        return Path(path)
