"""The ``[model]`` and ``[federated]`` tables of an experiment config, and the parsed setup.

``sim.config.experiment.load_config`` keeps these tables raw in ``ExperimentConfig.extra``; this
module turns them into frozen dataclasses and :func:`load_setup` bundles them with the
experiment and its feature spec (:class:`TrainSetup`), what every stage below the CLI
builds from. Errors are ``sim.config.experiment.ConfigError`` naming the file and the dotted key,
like the sim part's. Defaults are listed in the dataclasses.

Each dataclass checks its own fields (``__post_init__``, :mod:`sim.config.arguments`): built in
Python with a bad value it raises :class:`~sim.config.arguments.ArgumentError` naming the field
(``FederatedConfig(lr=-1)``: ``lr: must be > 0, got -1``), and the reader, which builds the same
dataclass from the table, words it for the file (``x.toml: federated.lr: must be > 0, got -1``).
What only a file can get wrong (unknown keys, a table where a value belongs) and what spans
tables stays with the readers.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Callable
from contextvars import ContextVar
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, TypeVar

from sim.config.arguments import ArgumentError, flag, integer, number, one_of
from sim.config.experiment import MAX_SAMPLES_PER_RUN, ConfigError, ExperimentConfig, load_config
from sim.datasets.recorder import results_dir
from sim.stability import EMPIRICAL_TOLERANCE, PLATOON_SIZE

from federated import registry
from federated.model.features import INPUT_FEATURES, PRESETS, FeatureSpec, make_feature_spec
from federated.model.gp.sgd_settings import SGDSettings

RUNNERS = ("inprocess", "flower")
OPTIMIZERS = ("adam", "sgd")


def ordered_methods(names) -> list[str]:
    """``names`` in the method table's order (:func:`federated.registry.ordered`), unknown ones after it, sorted."""
    return registry.ordered(names)


#: The method table :class:`ModelConfig` and :class:`PrivacySweepConfig` check names against: the registry's, or a
#: config's (its ``[methods]`` tables too) while :func:`parse_model` / :func:`parse_federated` build them.
_TABLE: ContextVar[dict | None] = ContextVar("method_table", default=None)


def method_table() -> dict:
    return _TABLE.get() or registry.methods()


def needs_base(spec: registry.MethodSpec, methods, table: dict) -> str | None:
    """The method a personalizing method's federation comes from (same family, sharing and options, no
    personalization) when none of ``methods`` is it, else None."""
    if spec.personalization == registry.NONE or not spec.federated:
        return None
    if getattr(registry.personalization(spec.personalization), "standalone", False):
        return None  # the strategy's own models on the vehicles (Ditto's personal ones): no global method needed
    for m in methods:
        other = table[m]
        if other.personalization == registry.NONE and other.federation == spec.federation:
            return None
    return next((m.name for m in table.values() if m.personalization == registry.NONE
                 and m.federation == spec.federation), "its federated method")


@dataclass(frozen=True)
class ModelConfig:
    """``[model]``: feature preset, inputs (dynamic only), prediction cap, methods to train."""

    preset: str = "paper"
    inputs: tuple[str, ...] | None = None  # None: the preset's default inputs
    cond_cap: int = 512  # max points a prediction conditions on
    methods: tuple[str, ...] = registry.DEFAULT_METHODS

    def __post_init__(self) -> None:
        preset = one_of("preset", self.preset, tuple(PRESETS))
        inputs = self.inputs
        if inputs is not None:
            if preset != "dynamic":
                raise ArgumentError("inputs", "only the dynamic preset takes custom inputs")
            if not isinstance(inputs, (list, tuple)) or not inputs or len(set(inputs)) != len(inputs):
                raise ArgumentError("inputs", f"must be a non-empty list of distinct feature names, got {inputs!r}")
            inputs = tuple(one_of("inputs", name, INPUT_FEATURES) for name in inputs)
        cond_cap = integer("cond_cap", self.cond_cap, 1)
        methods = self.methods
        if not isinstance(methods, (list, tuple)) or not methods:
            raise ArgumentError("methods", f"must be a non-empty list, got {methods!r}")
        table = method_table()
        methods = tuple(one_of("methods", m, tuple(table)) for m in methods)
        for m in methods:
            base = needs_base(table[m], methods, table)
            if base is not None:
                raise ArgumentError("methods", f"{m!r} personalizes the global model of its federated method {base!r}: "
                                               "list that too")
        _settle(self, preset=preset, inputs=inputs, cond_cap=cond_cap, methods=methods)


@dataclass(frozen=True)
class DPConfig:
    """``[federated] dp``: vehicle-level DP of every federated method (federated.federation.privacy).

    clip C (L2 norm of a round's update, flattened shared record: log-hyperparameters and
    mean weights), noise_multiplier z (noise N(0, (z·C)²) on the sum of clipped updates),
    delta δ at which ε is reported, noise_seed (default: the federation's seed).
    """

    clip: float
    noise_multiplier: float
    delta: float = 1e-5
    noise_seed: int | None = None

    def __post_init__(self) -> None:
        _settle(self, clip=number("dp.clip", self.clip, 0.0, strict=True),
                noise_multiplier=number("dp.noise_multiplier", self.noise_multiplier, 0.0, strict=True),
                delta=_delta("dp.delta", self.delta),
                noise_seed=None if self.noise_seed is None else integer("dp.noise_seed", self.noise_seed, 0))


@dataclass(frozen=True)
class PrivacySweepConfig:
    """``[federated] privacy_sweep``: the cost of privacy, ``make train`` retrains ``methods``
    under each noise multiplier (federated.pipelines.privacy_sweep).

    clip: a number, or "median" (the median update norm of a non-private run's rounds);
    repeats: noise seeds per level (RMSE averaged); methods: default the configured
    federated and personalized methods.
    """

    noise_multipliers: tuple[float, ...]
    clip: float | str = "median"
    delta: float = 1e-5
    repeats: int = 1
    methods: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        key = "privacy_sweep"
        levels = self.noise_multipliers
        if not isinstance(levels, (list, tuple)) or not levels:
            raise ArgumentError(f"{key}.noise_multipliers", f"must be a non-empty list of numbers > 0, got {levels!r}")
        levels = tuple(number(f"{key}.noise_multipliers", z, 0.0, strict=True) for z in levels)
        if len(set(levels)) != len(levels):
            raise ArgumentError(f"{key}.noise_multipliers", f"has repeated values: {list(levels)}")
        clip = self.clip
        if clip != "median":
            if isinstance(clip, str):
                raise ArgumentError(f"{key}.clip", f'must be a number > 0 or "median", got {clip!r}')
            clip = number(f"{key}.clip", clip, 0.0, strict=True)
        methods = self.methods
        if not isinstance(methods, (list, tuple)):
            raise ArgumentError(f"{key}.methods", f"must be a list of federated/personalized methods, got {methods!r}")
        table = method_table()
        for m in methods:
            if m not in table or not table[m].federated:
                raise ArgumentError(f"{key}.methods", f"{m!r} is not a federated or personalized method")
        for m in methods:
            if needs_base(table[m], methods, table) is not None:
                raise ArgumentError(f"{key}.methods", f"{m!r} personalizes its federated method's private model: list that too")
        _settle(self, noise_multipliers=levels, clip=clip, delta=_delta(f"{key}.delta", self.delta),
                repeats=integer(f"{key}.repeats", self.repeats, 1), methods=tuple(methods))


@dataclass(frozen=True)
class FederatedConfig:
    """``[federated]``: Algorithm 1-2 and Eq. 8 settings.

    rounds S, local_steps U, lr η, batch_size b, optimizer (adam|sgd), omega ω and
    personalization_steps of Eq. 8, seed (default: the experiment's), min_replies per
    round, round_timeout (s, 0 = none), runner (inprocess|flower), min_vehicles: the
    Flower runner's quorum, the vehicles that must have connected by the connect deadline
    for the run to go on without the others (None = every vehicle; in-process every
    vehicle always takes part).
    """

    rounds: int = 20
    local_steps: int = 25
    lr: float = SGDSettings.lr  # Algorithm 2's optimiser defaults live in SGDSettings
    batch_size: int = SGDSettings.batch_size
    optimizer: str = SGDSettings.optimizer
    omega: float = 1.0
    personalization_steps: int = 100
    seed: int = 0
    min_replies: int = 1
    round_timeout: float = 0.0
    runner: str = "inprocess"
    min_vehicles: int | None = None
    dp: DPConfig | None = None
    privacy_sweep: PrivacySweepConfig | None = None

    def __post_init__(self) -> None:
        _settle(self, rounds=integer("rounds", self.rounds, 1),
                local_steps=integer("local_steps", self.local_steps, 1),
                lr=number("lr", self.lr, 0.0, strict=True),
                batch_size=integer("batch_size", self.batch_size, 2),
                optimizer=one_of("optimizer", self.optimizer, OPTIMIZERS),
                omega=number("omega", self.omega, 0.0, strict=False),
                personalization_steps=integer("personalization_steps", self.personalization_steps, 0),
                seed=integer("seed", self.seed, 0),
                min_replies=integer("min_replies", self.min_replies, 1),
                round_timeout=number("round_timeout", self.round_timeout, 0.0, strict=False),
                runner=one_of("runner", self.runner, RUNNERS),
                min_vehicles=None if self.min_vehicles is None else integer("min_vehicles", self.min_vehicles, 1),
                dp=_part("dp", self.dp, DPConfig), privacy_sweep=_part("privacy_sweep", self.privacy_sweep, PrivacySweepConfig))


def _settle(settings, **checked) -> None:
    """Store the checked (normalised: ints, floats, tuples) field values of a frozen dataclass."""
    for name, value in checked.items():
        object.__setattr__(settings, name, value)


def _delta(argument: str, value: Any) -> float:
    value = number(argument, value, 0.0, strict=True)
    if value >= 1:
        raise ArgumentError(argument, f"must be < 1, got {value!r}")
    return value


def _part(argument: str, value: Any, cls: type) -> Any:
    """``value``: None or a ``cls`` (a settings table nested in another)."""
    if value is not None and not isinstance(value, cls):
        raise ArgumentError(argument, f"must be a federated.config.{cls.__name__} or None, got {type(value).__name__}")
    return value


def _fail(path: Path, key: str, message: str) -> ConfigError:
    return ConfigError(f"{path}: {key}: {message}")


def _choice(path: Path, key: str, value: Any, allowed) -> str:
    """``value`` if it is one of ``allowed``, else the file's ConfigError naming ``key`` (:func:`one_of`'s words)."""
    try:
        return one_of(key, value, tuple(allowed))
    except ArgumentError as exc:
        raise _fail(path, key, exc.problem) from None


Settings = TypeVar("Settings")


def _build(path: Path, table: str, make: Callable[[], Settings]) -> Settings:
    """``make()`` of a settings dataclass from a table: its :class:`ArgumentError` as the file's
    ConfigError naming ``table.<argument>`` (the same words)."""
    try:
        return make()
    except ArgumentError as exc:
        raise _fail(path, f"{table}.{exc.argument}", exc.problem) from None


def _check_keys(path: Path, raw: dict, classes, table: str) -> None:
    """Every key of ``raw`` a field of one of ``classes`` (a dataclass or a tuple of them); the error lists them all."""
    allowed = {f.name for cls in (classes if isinstance(classes, tuple) else (classes,)) for f in fields(cls)}
    for key in raw:
        if key not in allowed:
            raise _fail(path, f"{table}.{key}", f"unknown key (allowed: {', '.join(sorted(allowed))})")


#: The paper's claims a report can check: Exp. 1 (knowledge sharing from vehicles that saw other
#: manoeuvres) and Exp. 2 (personalization under heterogeneous classes); federated.report.train_sections.
PAPER_CLAIMS = ("knowledge_sharing", "heterogeneity")


@dataclass(frozen=True)
class ReportConfig:
    """``[report]``: what report.md checks the experiment against (nothing by default).

    ``paper_claims``: one of :data:`PAPER_CLAIMS`, the paper's experiment whose claims the
    report checks on this experiment's metrics.
    """

    paper_claims: str | None = None

    def __post_init__(self) -> None:
        if self.paper_claims is not None:
            one_of("paper_claims", self.paper_claims, PAPER_CLAIMS)


def parse_report(raw: dict | None, path: Path) -> ReportConfig:
    raw = dict(raw or {})
    _check_keys(path, raw, ReportConfig, "report")
    return _build(path, "report", lambda: ReportConfig(**raw))


def _with_table(table: dict | None, make: Callable[[], Settings]) -> Settings:
    """``make()`` with the method table ``table`` (None: the registry's) as :func:`method_table`."""
    token = _TABLE.set(table)
    try:
        return make()
    finally:
        _TABLE.reset(token)


def parse_model(raw: dict | None, path: Path, table: dict | None = None) -> ModelConfig:
    """The :class:`ModelConfig` keys of ``[model]`` (a recorded experiment's others are :func:`parse_prior`'s);
    ``table``: the method specs by name (the registry's and the config's ``[methods]``)."""
    raw = dict(raw or {})
    _check_keys(path, raw, ModelConfig, "model")
    return _with_table(table, lambda: _build(path, "model", lambda: ModelConfig(**raw)))


def _table(path: Path, key: str, value: Any, cls, required: tuple[str, ...]) -> dict:
    if not isinstance(value, dict):
        raise _fail(path, key, f"must be a table, e.g. {{{', '.join(f'{r} = ...' for r in required)}}}, got {value!r}")
    _check_keys(path, value, cls, key)
    for name in required:
        if name not in value:
            raise _fail(path, f"{key}.{name}", "missing")
    return value


def parse_dp(value: Any, path: Path) -> DPConfig | None:
    """``[federated] dp = {clip = C, noise_multiplier = z, delta = 1e-5}``."""
    if value is None:
        return None
    raw = _table(path, "federated.dp", value, DPConfig, ("clip", "noise_multiplier"))
    return _build(path, "federated", lambda: DPConfig(**raw))


def parse_privacy_sweep(value: Any, path: Path, model: ModelConfig, table: dict | None = None) -> PrivacySweepConfig | None:
    """``[federated] privacy_sweep = {noise_multipliers = [...], clip = "median", repeats = 1, methods = [...]}``."""
    if value is None:
        return None
    key = "federated.privacy_sweep"
    raw = _table(path, key, value, PrivacySweepConfig, ("noise_multipliers",))
    table = table if table is not None else method_table()
    private = [m for m in model.methods if table[m].federated]
    if not private:
        raise _fail(path, key, "model.methods has no federated method to make private")
    methods = raw.get("methods", private)
    if not isinstance(methods, list) or not methods:
        raise _fail(path, f"{key}.methods", f"must be a non-empty list of federated/personalized methods, got {methods!r}")
    for m in methods:
        if m not in private:
            raise _fail(path, f"{key}.methods", f"{m!r} is not a federated or personalized method of model.methods {private}")
    return _with_table(table, lambda: _build(path, "federated", lambda: PrivacySweepConfig(**{**raw, "methods": methods})))


def parse_federated(raw: dict | None, path: Path, default_seed: int, model: ModelConfig | None = None,
                    table: dict | None = None) -> FederatedConfig:
    """``[federated]`` (``seed`` default: the experiment's); its ``dp`` and ``privacy_sweep`` tables after the values."""
    raw = dict(raw or {})
    _check_keys(path, raw, FederatedConfig, "federated")
    values = {k: v for k, v in raw.items() if k not in ("dp", "privacy_sweep")}
    fed = _build(path, "federated", lambda: FederatedConfig(**{"seed": default_seed, **values}))
    return replace(fed, dp=parse_dp(raw.get("dp"), path),
                   privacy_sweep=parse_privacy_sweep(raw.get("privacy_sweep"), path, model or ModelConfig(), table))


PRIORS = ("calibrated", "none")
RESIDUAL_VARIANCES = ("scaled", "epistemic")  # as federated.model.kinds.physics_mean.RESIDUAL_VARIANCES


@dataclass(frozen=True)
class PriorConfig:
    """``[model]`` keys of a recorded experiment: the ``calibrated`` baseline and the GP prior built on it.

    prior: "calibrated" (every GP method models the residual of its car's calibrated law,
    :mod:`federated.model.kinds.physics_mean`) or "none"; residual_scale: "per_car" | "fleet" |
    a number c_r ≥ 0 (:mod:`federated.model.selection.residual_scale`); residual_scales: the candidate
    grid; calibration_lag (actuator lag in the fitted law), calibration_starts (refined
    starts of ``sim.recorded.calibration.calibrate``); fleet_law: also train ``federated_calibrated``
    and ``personalized_calibrated`` (:mod:`federated.model.kinds.fleet_law`); residual_variance:
    the physics-mean GP's predictive variance, "scaled" (c_r²·var r + σ_u²) or "epistemic"
    (var r + σ_u², whatever c_r; :meth:`federated.model.kinds.gp_driver.GPDriverModel.predict_dist`);
    setting_law: also train ``calibrated_setting``, the law conditioned on the ACC headway setting
    (:mod:`federated.model.kinds.setting_law`). The default "scaled" (and setting_law false) is left out of :meth:`record` (so of model_hash and metrics.json
    ``settings.prior``): a config without the key hashes and writes as before it existed.
    """

    prior: str = "calibrated"
    residual_scale: str | float = "per_car"
    residual_scales: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)  # the c_r candidates
    calibration_lag: bool = True
    calibration_starts: int = 2
    fleet_law: bool = False
    residual_variance: str = "scaled"
    setting_law: bool = False

    def __post_init__(self) -> None:
        prior = one_of("prior", self.prior, PRIORS)
        scale = self.residual_scale
        if not (scale in ("per_car", "fleet") or (not isinstance(scale, (bool, str)) and isinstance(scale, (int, float)))):
            raise ArgumentError("residual_scale", f"must be per_car, fleet or a number >= 0, got {scale!r}")
        if not isinstance(scale, str):
            scale = number("residual_scale", scale, 0.0, strict=False)
        grid = self.residual_scales
        if not isinstance(grid, (list, tuple)) or not grid:
            raise ArgumentError("residual_scales", f"must be a non-empty list of numbers >= 0, got {grid!r}")
        grid = tuple(sorted({number("residual_scales", g, 0.0, strict=False) for g in grid}))
        _settle(self, prior=prior, residual_scale=scale, residual_scales=grid,
                calibration_lag=flag("calibration_lag", self.calibration_lag),
                calibration_starts=integer("calibration_starts", self.calibration_starts, 1),
                fleet_law=flag("fleet_law", self.fleet_law),
                residual_variance=one_of("residual_variance", self.residual_variance, RESIDUAL_VARIANCES),
                setting_law=flag("setting_law", self.setting_law))

    def record(self) -> dict:
        """The settings as recorded (model_hash, ``settings.prior``): asdict without a default residual_variance
        or a false setting_law."""
        out = asdict(self)
        if out["residual_variance"] == "scaled":
            del out["residual_variance"]
        if not out["setting_law"]:
            del out["setting_law"]
        return out


PRIOR_KEYS = {f.name for f in fields(PriorConfig)}


def parse_prior(raw: dict, path: Path) -> PriorConfig:
    """The :class:`PriorConfig` keys of ``[model]`` (the others are :func:`parse_model`'s)."""
    return _build(path, "model", lambda: PriorConfig(**raw))


# -- [replay] -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ReplaySettings:
    """The ``[replay]`` table: ``methods`` (list; default every method with models), ``platoon_size`` (8),
    ``settle`` (s, 10), ``tail`` (s, 60), ``stability_scenario`` (profile name), ``tolerance`` (0.01: a ratio
    ≤ 1.01 is not amplifying), ``sample`` (replay this many vehicles, a seeded sample stratified by family;
    default all). Sizes are bounded by ``MAX_SAMPLES_PER_RUN``: ``settle`` and ``tail`` each, and the platoon
    run's vehicle-samples, platoon_size × (settle + scenario + tail) / step_length. Parsed with the rest of
    the config (:func:`load_setup`), before any work."""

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


@dataclass(frozen=True)
class PluginsConfig:
    """``[plugins]``: ``modules``, a user's Python modules (dotted names, or ``.py`` files relative to the
    config's folder) imported before the rest of the config is validated; they register families,
    strategies, personalizations and methods (:mod:`federated.registry`, docs/extending.md)."""

    modules: tuple[str, ...] = ()


def parse_plugins(raw: dict | None, path: Path) -> PluginsConfig:
    """Validate ``[plugins]`` and import its modules (on every process that reads the config: Flower nodes too)."""
    raw = dict(raw or {})
    _check_keys(path, raw, PluginsConfig, "plugins")
    modules = raw.get("modules", [])
    if not isinstance(modules, list) or not all(isinstance(m, str) and m.strip() for m in modules):
        raise _fail(path, "plugins.modules", f"must be a list of module names or .py files, got {modules!r}")
    try:
        registry.load_plugins(modules, Path(path).resolve().parent)
    except registry.PluginError as exc:
        raise _fail(path, "plugins.modules", str(exc)) from None
    return PluginsConfig(tuple(modules))


STRUCTURE = ("family", "sharing", "personalization")  # a [methods.<name>] table's keys that say what the method is


def _method_owners(spec: registry.MethodSpec) -> list[type]:
    """The plug-in classes whose Options a method's options set: its family, strategy and personalization."""
    owners = [registry.family(spec.family)]
    if spec.federated:
        owners.append(registry.strategy(spec.sharing))
    if spec.personalization != registry.NONE:
        owners.append(registry.personalization(spec.personalization))
    return owners


def check_method(spec: registry.MethodSpec, path: Path, key: str) -> None:
    """ConfigError unless every option of ``spec`` belongs to its family, strategy or personalization and is valid."""
    try:
        owners = _method_owners(spec)
    except registry.PluginError as exc:
        raise _fail(path, key, str(exc)) from None
    allowed = {f.name for cls in owners for f in fields(cls.Options)}
    for name in spec.options:
        if name not in allowed:
            raise _fail(path, f"{key}.{name}", f"unknown key (allowed: {', '.join(sorted(set(STRUCTURE) | allowed))})")
    for cls in owners:
        try:
            registry.options_of(cls, spec)
        except (ValueError, TypeError) as exc:
            raise _fail(path, f"{key}.{exc}" if ": " in str(exc) else key, "" if ": " in str(exc) else str(exc)) from None


def parse_methods(raw: dict | None, path: Path) -> dict[str, registry.MethodSpec]:
    """The method table of the experiment: the registry's, with ``[methods.<name>]`` tables setting a registered
    method's options or defining a new method (``family``, ``sharing``, optional ``personalization``, its options)."""
    table = registry.methods()
    for name, entry in (raw or {}).items():
        key = f"methods.{name}"
        if not isinstance(entry, dict):
            raise _fail(path, key, f"must be a table of the method's keys, got {entry!r}")
        entry = dict(entry)
        given = {k: entry.pop(k) for k in STRUCTURE if k in entry}
        if name in table:
            base = table[name]
            for k, v in given.items():
                if v != getattr(base, k):
                    raise _fail(path, f"{key}.{k}", f"{name!r} is a registered method ({base.family} × {base.sharing} × "
                                f"{base.personalization}): its {k} cannot change; give the variant a new name")
            spec = registry.with_options(base, **entry)
        else:
            if not isinstance(name, str) or not name.isidentifier():
                raise _fail(path, key, "a method name must be an identifier (letters, digits, _)")
            for k in ("family", "sharing"):
                if k not in given:
                    raise _fail(path, f"{key}.{k}", "missing (a new method names its family and its sharing)")
            for k, v in given.items():
                if not isinstance(v, str):
                    raise _fail(path, f"{key}.{k}", f"must be a registered name, got {v!r}")
            _choice(path, f"{key}.family", given["family"], registry.names("family"))
            _choice(path, f"{key}.sharing", given["sharing"], registry.SHARINGS_WITHOUT_STRATEGY + registry.names("strategy"))
            _choice(path, f"{key}.personalization", given.get("personalization", registry.NONE),
                    (registry.NONE,) + registry.names("personalization"))
            spec = registry.MethodSpec(name, given["family"], given["sharing"], given.get("personalization", registry.NONE),
                                       entry)
        check_method(spec, path, key)
        table[name] = spec
    return table


@dataclass(frozen=True)
class TrainSetup:
    """A parsed experiment with its model and federated settings (``prior``: recorded experiments only).

    ``table``: every method spec by name (the registry's, with the config's ``[methods]``); ``plugins``: the
    user modules the config loaded.
    """

    experiment: ExperimentConfig
    model: ModelConfig
    fed: FederatedConfig
    features: FeatureSpec
    prior: PriorConfig | None = None
    report: ReportConfig = ReportConfig()
    table: dict = field(default_factory=registry.methods, compare=False)
    plugins: PluginsConfig = PluginsConfig()
    replay: "ReplaySettings" = field(default_factory=lambda: ReplaySettings())
    methods_configured: bool = False  # whether the config has [methods] or [plugins] (then model_hash records the specs)

    def method(self, name: str) -> registry.MethodSpec:
        """The spec of method ``name`` as this experiment configures it."""
        if name not in self.table:
            raise registry.PluginError(f"unknown method {name!r} (known: {', '.join(self.table)})")
        return self.table[name]

    @property
    def trained_methods(self) -> tuple[str, ...]:
        """Every method ``make train`` trains, in table order: ``[model] methods``, and on recorded data the
        car's calibrated law and the methods of the ``fleet_law`` / ``setting_law`` flags."""
        names = list(self.model.methods)
        if self.prior is not None:
            names.append(registry.RECORDED_BASELINE)
            for flag, added in registry.FLAG_METHODS.items():
                if getattr(self.prior, flag):
                    names += added
        return tuple(registry.ordered(dict.fromkeys(names)))

    @property
    def calibrated_prior(self) -> bool:
        """Whether every GP models the residual of its car's law (``[model] prior`` names a method)."""
        return self.prior is not None and self.prior.prior != "none"

    @property
    def prior_method(self) -> str:
        """The method whose per-car model is the GP's prior mean (and every car's baseline law)."""
        return self.prior.prior if self.calibrated_prior else registry.RECORDED_BASELINE

    @property
    def data_dir(self) -> Path:
        return results_dir() / self.experiment.name / "data"

    @property
    def out_dir(self) -> Path:
        return results_dir() / self.experiment.name

    @property
    def model_hash(self) -> str:
        """sha256 of what the models depend on: [model], [federated] (but the runner, which
        gives the same parameters, and min_vehicles, which lets a Flower run go on without
        absent vehicles and changes nothing when all take part), the feature spec and the
        simulation part's ``sim_hash``."""
        fed = {k: v for k, v in asdict(self.fed).items() if k not in ("runner", "min_vehicles")}
        part = {"model": asdict(self.model), "federated": fed, "features": self.features.to_dict(),
                "sim_hash": self.experiment.sim_hash}
        if self.prior is not None:  # a [recorded] experiment's calibrated prior settings
            part["prior"] = self.prior.record()
        if self.methods_configured:  # [methods] / [plugins]: what each trained method is
            part["methods"] = {m: self.method(m).record() for m in self.trained_methods}
            part["plugins"] = list(self.plugins.modules)
        return hashlib.sha256(json.dumps(part, sort_keys=True, default=list).encode()).hexdigest()


def check_fleet(path: Path, fed: FederatedConfig, vehicles: int, where: str = "") -> None:
    """ConfigError unless ``[federated] min_replies`` and ``min_vehicles`` fit a fleet of ``vehicles``
    (``where``: how the count is known, e.g. "in its datasets")."""
    if fed.min_replies > vehicles:
        raise _fail(path, "federated.min_replies", f"{fed.min_replies} is more than the experiment's "
                    f"{vehicles} vehicle(s){where}: no round could aggregate")
    if fed.min_vehicles is not None and fed.min_vehicles > vehicles:
        raise _fail(path, "federated.min_vehicles", f"{fed.min_vehicles} is more than the experiment's "
                    f"{vehicles} vehicle(s){where}")


def load_setup(config: Path | ExperimentConfig, runner: str | None = None) -> TrainSetup:
    """Parse a config (a path, or an already parsed :class:`~sim.config.experiment.ExperimentConfig`, e.g. of
    :func:`sim.config.experiment.parse_config`); ``runner`` (inprocess|flower) overrides ``[federated].runner``."""
    exp = config if isinstance(config, ExperimentConfig) else load_config(config)
    plugins = parse_plugins(exp.extra.get("plugins"), exp.path)  # first: its modules may register what the rest names
    table = parse_methods(exp.extra.get("methods"), exp.path)
    raw_model = dict(exp.extra.get("model") or {})
    raw_prior = {k: raw_model.pop(k) for k in list(raw_model) if k in PRIOR_KEYS}
    if raw_prior and not exp.segment_data:
        raise _fail(exp.path, f"model.{sorted(raw_prior)[0]}", "only an experiment on [recorded] data has a calibrated baseline")
    # one [model] table, two dataclasses: a typo names every key it could have meant
    _check_keys(exp.path, {**raw_model, **raw_prior}, (ModelConfig, PriorConfig) if exp.segment_data else ModelConfig, "model")
    prior = parse_prior(raw_prior, exp.path) if exp.segment_data else None
    model = parse_model(raw_model, exp.path, table)
    fed = parse_federated(exp.extra.get("federated"), exp.path, exp.seed, model, table)
    if runner is not None:
        if runner not in RUNNERS:
            raise ConfigError(f"--runner must be inprocess or flower, got {runner!r}")
        fed = replace(fed, runner=runner)
    # the vehicles of a [recorded] experiment are known only after import (their data decide it):
    # check_fleet runs again when the data are read, before any work
    if not exp.segment_data:
        check_fleet(exp.path, fed, len(exp.vehicles))
    if fed.min_vehicles is not None:
        if fed.min_vehicles < fed.min_replies:
            raise _fail(exp.path, "federated.min_vehicles", f"{fed.min_vehicles} is below federated.min_replies = "
                        f"{fed.min_replies}: a fleet of {fed.min_vehicles} could never aggregate a round")
    private = "federated.dp" if fed.dp is not None else "federated.privacy_sweep" if fed.privacy_sweep is not None else None
    if prior is not None and prior.prior == "calibrated" and prior.residual_scale == "fleet" and private:
        # c_r is fitted on the private model after the federation: from other cars' data it would leak
        raise _fail(exp.path, private, 'model.residual_scale = "fleet" picks c_r from every car\'s training files, '
                    'so a private model would depend on other cars\' data: use "per_car" or a number')
    if prior is not None and prior.fleet_law and fed.dp is not None:
        # federated_calibrated averages the cars' law parameters outside DP-FedAvg: no noise, no clip
        raise _fail(exp.path, "federated.dp", "model.fleet_law = true shares every car's calibrated law "
                    "(federated_calibrated) without noise, outside the DP guarantee: set fleet_law = false")
    if prior is not None and prior.prior == "calibrated" and model.preset != "dynamic":
        raise _fail(exp.path, "model.prior", "the calibrated prior mean needs preset = \"dynamic\"")
    report = parse_report(exp.extra.get("report"), exp.path)
    replay = parse_replay(exp.extra.get("replay"), exp)
    setup = TrainSetup(exp, model, fed, make_feature_spec(model.preset, model.inputs), prior, report, table=table,
                       plugins=plugins, methods_configured="methods" in exp.extra or "plugins" in exp.extra,
                       replay=replay)
    check_families(setup)
    return setup


def folds_problem(spec: registry.MethodSpec, setup: TrainSetup) -> str | None:
    """Why the strategy options ``spec`` sets to "folds" cannot be chosen on training folds here (None: they can)."""
    keys = registry.folds_keys(spec)
    if keys and setup.fed.runner != "inprocess":
        return (f'{keys[0]}: "{registry.FOLDS}" is chosen in-process on training folds, and the Flower nodes read '
                "the config: give a value to run on Flower")
    vehicles = None if setup.experiment.segment_data else len(setup.experiment.vehicles)
    for key in keys:
        if not registry.folds_grid(spec, key, vehicles):
            return (f"{key}: the grid to choose it from on training folds is empty ({spec.sharing} states none"
                    f"{' within the fleet' if key == 'k' else ''}): give a value")
    return None


def check_families(setup: TrainSetup) -> None:
    """ConfigError naming the method when a trained method's family cannot run on the experiment (its ``problem``)."""
    for name in setup.trained_methods:
        spec = setup.method(name)
        cls = registry.family(spec.family)
        family = cls(registry.options_of(cls, spec), setup)
        problem = family.problem()
        for owner in _method_owners(spec)[1:]:  # the strategy and personalization over this family
            problem = problem or owner.problem(family, setup, registry.options_of(owner, spec))
        problem = problem or folds_problem(spec, setup)
        if problem is not None:
            key = f"methods.{name}" if name in (setup.experiment.extra.get("methods") or {}) else "model.methods"
            option, _, why = problem.partition(": ")
            if why and option in spec.options:  # the option at fault (IFCA's k) names the key
                key, problem = f"methods.{name}.{option}", why
            raise _fail(setup.experiment.path, key, f"{name!r} ({spec.family}) cannot run here: {problem}")
