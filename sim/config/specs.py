"""The parts of an experiment config, parsed and validated: profiles, vehicle classes, vehicles.

:mod:`sim.config.experiment` assembles them (with the tables the rooms above parse: recorded data,
networks, sampled fleets; :mod:`sim.config.tables`) into an
:class:`~sim.config.experiment.ExperimentConfig`; the modules that build on the parts
(:mod:`sim.sumo.profiles`, :mod:`sim.datasets.fleet`, :mod:`sim.sumo.native`) import the types from
here. Every error is a :class:`ConfigError` whose message names the file and the dotted key.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.config.tables import CLASS_MODELS, class_parser

PROFILE_KINDS = ("cruise", "decel", "accel", "oscillation", "csv")
MAX_SAMPLES_PER_RUN = 1_000_000  # rows of one simulation (27.8 h at 0.1 s; ~80 MB of CSV)
MIN_STEP_LENGTH = 0.001  # s: SUMO's time resolution (steps are whole milliseconds)
MAX_STEP_LENGTH = 1.0  # s: the longest step_length
MAX_NAME_LENGTH = 64
# Vehicle, class and profile names name files (<vehicle>__<scenario>.csv): ASCII letters,
# digits, '.', '-', '_', starting with a letter or digit, no '__' and no trailing '_' (so
# the '__' separator splits a file name one way only).
_NAME = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9.-]|_(?!_))*(?<!_)")
LANE_SPEED = 70.0  # m/s, the lane speed limit of the road of every simulated run (sim.sumo.network): far above
# any scenario, it never clamps a command; a profile faster than it is refused
SPEED_KEYS = ("speed", "speed_start", "speed_end", "speed_high", "speed_low")

# Allowed keys per profile kind: key -> (type, default or REQUIRED). Units in ProfileSpec.
_REQUIRED = object()
_PROFILE_KEYS: dict[str, dict[str, tuple[type, Any]]] = {
    "cruise": {"speed": (float, _REQUIRED), "duration": (float, _REQUIRED)},
    "decel": {"speed_start": (float, _REQUIRED), "speed_end": (float, _REQUIRED),
              "rate": (float, _REQUIRED), "start": (float, 0.0), "duration": (float, _REQUIRED)},
    "accel": {"speed_start": (float, _REQUIRED), "speed_end": (float, _REQUIRED),
              "rate": (float, _REQUIRED), "start": (float, 0.0), "duration": (float, _REQUIRED)},
    "oscillation": {"speed_high": (float, _REQUIRED), "speed_low": (float, _REQUIRED),
                    "decel_rate": (float, _REQUIRED), "accel_rate": (float, _REQUIRED),
                    "cruise_before": (float, _REQUIRED), "hold_low": (float, _REQUIRED),
                    "duration": (float, _REQUIRED)},
    "csv": {"path": (str, _REQUIRED), "time_column": (str, "time"),
            "speed_column": (str, "speed"), "duration": (float, None)},
}


class ConfigError(ValueError):
    """A config is malformed; the message names the file and the key."""


@dataclass(frozen=True)
class ProfileSpec:
    """One leader speed profile (all speeds m/s, rates m/s² as positive magnitudes, times s).

    ``cruise``: constant ``speed`` for ``duration``.
    ``decel``/``accel``: ``speed_start`` until ``start``, then a constant ``rate`` ramp to
    ``speed_end``, held until ``duration``.
    ``oscillation``: ``speed_high`` for ``cruise_before``, ramp down at ``decel_rate`` to
    ``speed_low``, hold ``hold_low``, ramp up at ``accel_rate`` to ``speed_high``, cruise
    until ``duration``.
    ``csv``: a recorded ``time_column``/``speed_column`` file (``path`` relative to the
    config's folder, or to ``base_dir`` of :func:`sim.config.experiment.parse_config`), linearly resampled to the step; ``duration`` defaults to the recorded span.
    """

    name: str
    kind: str
    params: tuple[tuple[str, Any], ...]  # sorted (key, value) pairs, validated per kind
    source: Path  # the config file the profile came from (for messages, csv paths)

    def get(self, key: str) -> Any:
        return dict(self.params)[key]

    @property
    def duration(self) -> float | None:
        """Total time (s), or None for a csv profile that spans its whole file."""
        return dict(self.params).get("duration")

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, **{k: (str(v) if isinstance(v, Path) else v) for k, v in self.params}}


@dataclass(frozen=True)
class VehicleClass:
    """An AV class of Eq. 1-2: u = k_s·(gap − v·tau − delta) + k_v·(v_leader − v) + k_a·a.

    ``K`` = (k_s 1/s², k_v 1/s, k_a −), ``tau`` s, ``delta`` m, ``a_min`` < 0 < ``a_max``
    m/s², ``actuator_lag`` τ_a s (0: a = clip(u)), noise σ on the measured gap (m) and
    speeds (m/s), drawn once per step.
    """

    name: str
    K: tuple[float, float, float]
    tau: float
    delta: float
    a_min: float
    a_max: float
    actuator_lag: float = 0.0
    noise_gap: float = 0.0
    noise_speed: float = 0.0

    @property
    def k_s(self) -> float:
        return self.K[0]

    @property
    def k_v(self) -> float:
        return self.K[1]

    @property
    def k_a(self) -> float:
        return self.K[2]

    def equilibrium_gap(self, speed: float) -> float:
        """d* = v·τ* + δ* (m) at ``speed`` (m/s); arrays work elementwise."""
        return speed * self.tau + self.delta

    def as_dict(self) -> dict[str, Any]:
        return {"K": list(self.K), "tau": self.tau, "delta": self.delta, "a_min": self.a_min,
                "a_max": self.a_max, "actuator_lag": self.actuator_lag,
                "noise_gap": self.noise_gap, "noise_speed": self.noise_speed}


@dataclass(frozen=True)
class VehicleSpec:
    """One AV follower: its class name and the scenarios (profile names) it trains on."""

    name: str
    class_name: str
    train: tuple[str, ...]


class ConfigReader:
    """Typed access to one TOML table with messages naming file and dotted key.

    ``path`` is what messages name (the file, or ``<config NAME>`` for a config given as
    text or a dict); ``base_dir`` is where relative file paths resolve (default: the
    file's folder).
    """

    def __init__(self, path: Path, base_dir: Path | None = None):
        self.path = path
        self.base_dir = Path(base_dir) if base_dir is not None else path.parent

    def fail(self, key: str, message: str) -> ConfigError:
        return ConfigError(f"{self.path}: {key}: {message}")

    def table(self, raw: dict, key: str) -> dict:
        value = raw.get(key.rsplit(".", 1)[-1])
        if not isinstance(value, dict):
            raise self.fail(key, f"must be a table, got {type_name(value)}")
        return value

    def number(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f"must be a number, got {type_name(value)} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(key, f"must be finite, got {value}")
        return value

    def check_keys(self, raw: dict, allowed: set[str] | dict, prefix: str) -> None:
        for key in raw:
            if key not in allowed:
                where = f"{prefix}.{key}" if prefix else key
                raise self.fail(where, f"unknown key (allowed: {', '.join(sorted(allowed))})")


def name_problem(name: Any) -> str | None:
    """Why ``name`` cannot name a vehicle, class or scenario (None if it can)."""
    if not isinstance(name, str) or not name:
        return "must be a non-empty string"
    if len(name) > MAX_NAME_LENGTH:
        return f"is {len(name)} characters long, the limit is {MAX_NAME_LENGTH} (names name files)"
    if not _NAME.fullmatch(name):
        return ("names use ASCII letters, digits, '.', '-' and single '_', start with a letter or digit "
                "and do not end with '_' (they name files <vehicle>__<scenario>.csv)")
    return None


def _shown(name: str) -> str:
    """A name as it appears in a dotted key of a message (long names cut)."""
    return name if len(name) <= 40 else f"{name[:40]}…"


def check_name(r: "ConfigReader", table: str, name: str) -> None:
    problem = name_problem(name)
    if problem:
        raise r.fail(f"{table}.{_shown(name)}", f"bad name {_shown(name)!r}: {problem}")


def type_name(value: Any) -> str:
    return "missing" if value is None else type(value).__name__


def positive_number(r: ConfigReader, value: float, key: str, *, strict: bool = True) -> float:
    if (value <= 0) if strict else (value < 0):
        raise r.fail(key, f"must be {'>' if strict else '>='} 0, got {value}")
    return value


def parse_profile(r: ConfigReader, name: str, raw: Any) -> ProfileSpec:
    prefix = f"profiles.{name}"
    if not isinstance(raw, dict):
        raise r.fail(prefix, f"must be a table, got {type_name(raw)}")
    kind = raw.get("kind")
    if kind not in PROFILE_KINDS:
        raise r.fail(f"{prefix}.kind", f"must be one of {', '.join(PROFILE_KINDS)}, got {kind!r}")
    spec = _PROFILE_KEYS[kind]
    r.check_keys(raw, {"kind", *spec}, prefix)
    params: dict[str, Any] = {}
    for key, (typ, default) in spec.items():
        where = f"{prefix}.{key}"
        if key not in raw:
            if default is _REQUIRED:
                raise r.fail(where, f"missing (required for kind {kind!r})")
            params[key] = default
            continue
        value = raw[key]
        if typ is float:
            params[key] = positive_number(r, r.number(value, where), where, strict=key in ("duration", "rate", "decel_rate", "accel_rate"))
        elif not isinstance(value, str) or not value:
            raise r.fail(where, f"must be a non-empty string, got {type_name(value)} {value!r}")
        else:
            params[key] = value
    for key in SPEED_KEYS:
        if key in params and params[key] > LANE_SPEED:
            raise r.fail(f"{prefix}.{key}", f"{params[key]} m/s is above the road's speed limit of {LANE_SPEED} m/s")
    _check_profile_shape(r, prefix, kind, params)
    if kind == "csv":
        csv_path = Path(params["path"])
        params["path"] = csv_path if csv_path.is_absolute() else (r.base_dir / csv_path)
        if params["path"].is_dir():
            raise r.fail(f"{prefix}.path", f"{params['path']} is a folder, not a CSV file")
        if not params["path"].is_file():
            raise r.fail(f"{prefix}.path", f"file not found: {params['path']}")
    return ProfileSpec(name=name, kind=kind, params=tuple(sorted(params.items())), source=r.path)


def _check_profile_shape(r: ConfigReader, prefix: str, kind: str, p: dict[str, Any]) -> None:
    """Speeds ordered as the kind says and every phase fits inside ``duration``."""
    if kind in ("decel", "accel"):
        lower, higher = ("speed_end", "speed_start") if kind == "decel" else ("speed_start", "speed_end")
        if not p[lower] < p[higher]:
            raise r.fail(f"{prefix}.speed_end", f"{kind} needs {lower} < {higher}, got {p[lower]} and {p[higher]}")
        end = p["start"] + abs(p["speed_end"] - p["speed_start"]) / p["rate"]
        if end > p["duration"] + 1e-9:
            raise r.fail(f"{prefix}.duration", f"the ramp ends at {end:g} s, after duration {p['duration']:g} s")
    elif kind == "oscillation":
        if not p["speed_low"] < p["speed_high"]:
            raise r.fail(f"{prefix}.speed_low", f"must be < speed_high, got {p['speed_low']} and {p['speed_high']}")
        span = p["speed_high"] - p["speed_low"]
        end = p["cruise_before"] + span / p["decel_rate"] + p["hold_low"] + span / p["accel_rate"]
        if end > p["duration"] + 1e-9:
            raise r.fail(f"{prefix}.duration", f"the oscillation ends at {end:g} s, after duration {p['duration']:g} s")


def parse_class(r: ConfigReader, name: str, raw: Any, prefix: str | None = None) -> VehicleClass:
    """Validate one class table (``prefix``: its dotted key in messages, default ``classes.<name>``)."""
    prefix = prefix or f"classes.{name}"
    if not isinstance(raw, dict):
        raise r.fail(prefix, f"must be a table, got {type_name(raw)}")
    if raw.get("model", "linear_acc") != "linear_acc":  # "sumo": SUMO's own car-following models (sim.sumo.native)
        if raw["model"] not in CLASS_MODELS:
            models = " or ".join(repr(m) for m in ("linear_acc", *CLASS_MODELS))
            raise r.fail(f"{prefix}.model", f"must be {models}, got {raw['model']!r}")
        return class_parser(raw["model"])(r, name, raw, prefix)
    raw = {k: v for k, v in raw.items() if k != "model"}
    required = ("K", "tau", "delta", "a_min", "a_max")
    optional = ("actuator_lag", "noise_gap", "noise_speed")
    r.check_keys(raw, {*required, *optional}, prefix)
    for key in required:
        if key not in raw:
            raise r.fail(f"{prefix}.{key}", "missing")
    K = raw["K"]
    if not isinstance(K, list) or len(K) != 3:
        raise r.fail(f"{prefix}.K", f"must be a list [k_s, k_v, k_a] of 3 numbers, got {K!r}")
    gains = tuple(r.number(k, f"{prefix}.K[{i}]") for i, k in enumerate(K))
    if gains[0] < 0 or gains[1] < 0:
        raise r.fail(f"{prefix}.K", f"k_s and k_v must be >= 0, got {list(gains)}")
    if gains[0] == 0 and gains[1] == 0:
        raise r.fail(f"{prefix}.K", "k_s and k_v cannot both be 0 (the follower would ignore its leader)")
    if gains[2] >= 1:
        raise r.fail(f"{prefix}.K[2]", f"k_a must be < 1 (a = u/(1 − k_a) has no solution otherwise), got {gains[2]}")
    num = {k: r.number(raw[k], f"{prefix}.{k}") for k in (*required[1:], *[o for o in optional if o in raw])}
    positive_number(r, num["tau"], f"{prefix}.tau")
    positive_number(r, num["delta"], f"{prefix}.delta", strict=False)
    if num["a_min"] >= 0:
        raise r.fail(f"{prefix}.a_min", f"must be < 0, got {num['a_min']}")
    if num["a_max"] <= 0:
        raise r.fail(f"{prefix}.a_max", f"must be > 0, got {num['a_max']}")
    for key in optional:
        if key in num:
            positive_number(r, num[key], f"{prefix}.{key}", strict=False)
    return VehicleClass(name=name, K=gains, tau=num["tau"], delta=num["delta"], a_min=num["a_min"],
                        a_max=num["a_max"], actuator_lag=num.get("actuator_lag", 0.0),
                        noise_gap=num.get("noise_gap", 0.0), noise_speed=num.get("noise_speed", 0.0))


def name_list(r: ConfigReader, value: Any, key: str, known: dict, *, allow_empty: bool) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise r.fail(key, f"must be a list of profile names, got {value!r}")
    if not value and not allow_empty:
        raise r.fail(key, "must name at least one scenario")
    if len(set(value)) != len(value):
        raise r.fail(key, f"names a scenario twice: {value}")
    for v in value:
        if v not in known:
            raise r.fail(key, f"scenario {v!r} is not defined under [profiles] (defined: {', '.join(known)})")
    return tuple(value)
