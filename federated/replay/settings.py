"""The ``[replay]`` table of an experiment config (typed, validated).

``methods`` (list; default every method with models), ``platoon_size`` (8), ``settle``
(s, 10), ``tail`` (s, 60), ``stability_scenario`` (profile name), ``tolerance`` (0.01: a
ratio ≤ 1.01 is not amplifying), ``sample`` (replay this many vehicles, a seeded sample
stratified by family; default all). Errors are ``sim.config.experiment.ConfigError`` naming the file
and the key. Sizes are bounded by ``sim.config.experiment.MAX_SAMPLES_PER_RUN``: ``settle`` and
``tail`` each, and the platoon run's vehicle-samples, platoon_size × (settle + scenario +
tail) / step_length.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from sim.config.experiment import MAX_SAMPLES_PER_RUN, ConfigError, ExperimentConfig
from sim.stability import EMPIRICAL_TOLERANCE, PLATOON_SIZE


@dataclass(frozen=True)
class ReplaySettings:
    """The ``[replay]`` table (see the module docstring)."""

    methods: tuple[str, ...] | None = None
    platoon_size: int = PLATOON_SIZE
    settle: float = 10.0
    tail: float = 60.0
    stability_scenario: str | None = None
    tolerance: float = EMPIRICAL_TOLERANCE
    sample: int | None = None  # vehicles replayed (federated.replay.sample); None: all


def parse_replay(raw: dict | None, exp: ExperimentConfig) -> ReplaySettings:
    """Validate ``[replay]``; errors name the file and the key."""
    raw = dict(raw or {})
    path = exp.path
    allowed = {f.name for f in dataclasses.fields(ReplaySettings)}
    for key in raw:
        if key not in allowed:
            raise ConfigError(f"{path}: replay.{key}: unknown key (allowed: {', '.join(sorted(allowed))})")
    d = ReplaySettings()
    methods = raw.get("methods", d.methods)
    if methods is not None:
        if not isinstance(methods, list) or not methods or not all(isinstance(m, str) and m for m in methods):
            raise ConfigError(f"{path}: replay.methods: must be a non-empty list of method names, got {methods!r}")
        methods = tuple(dict.fromkeys(methods))

    def number(key: str, lo: float, strict: bool) -> float:
        value = raw.get(key, getattr(d, key))
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or value < lo or (strict and value == lo):
            raise ConfigError(f"{path}: replay.{key}: must be a number {'>' if strict else '>='} {lo:g}, got {value!r}")
        return float(value)

    size = raw.get("platoon_size", d.platoon_size)
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ConfigError(f"{path}: replay.platoon_size: must be an integer >= 1, got {size!r}")
    sample = raw.get("sample", d.sample)
    if sample is not None and (isinstance(sample, bool) or not isinstance(sample, int) or sample < 1):
        raise ConfigError(f"{path}: replay.sample: must be an integer >= 1 (vehicles replayed), got {sample!r}")
    scenario = raw.get("stability_scenario", d.stability_scenario)
    if scenario is not None and scenario not in exp.profiles:
        raise ConfigError(f"{path}: replay.stability_scenario: unknown profile {scenario!r} "
                          f"(profiles: {', '.join(exp.profiles)})")
    settle, tail = number("settle", 0.0, False), number("tail", 0.0, False)
    dt = exp.step_length
    for key, value in (("settle", settle), ("tail", tail)):
        if value / dt > MAX_SAMPLES_PER_RUN:
            raise ConfigError(f"{path}: replay.{key}: {value:g} s gives {value / dt:.3g} samples at step_length {dt} s, "
                              f"above the limit of {MAX_SAMPLES_PER_RUN} samples per run")
    name = scenario if scenario is not None else next(iter(exp.test), None)
    duration = (exp.profiles[name].duration or 0.0) if name is not None else 0.0
    samples = size * (settle + duration + tail) / dt
    if samples > MAX_SAMPLES_PER_RUN:
        raise ConfigError(f"{path}: replay.platoon_size: {size} followers × (settle + {name} + tail) gives {samples:.3g} "
                          f"vehicle-samples, above the limit of {MAX_SAMPLES_PER_RUN} samples per run")
    return ReplaySettings(methods=methods, platoon_size=size, settle=settle, tail=tail, stability_scenario=scenario,
                          tolerance=number("tolerance", 0.0, False), sample=sample)
