"""Experiment configs: parse and validate a TOML file (or TOML text, or a dict) into frozen dataclasses.

The layout is the contract of docs/ARCHITECTURE.md. Every error is a
:class:`ConfigError` whose message names the file and the dotted key, e.g.
``scenarios/x.toml: classes.acc.tau: must be > 0, got -1.0``. The tables ``model``,
``federated`` and ``replay`` belong to ``federated.config`` and are kept raw in
:attr:`ExperimentConfig.extra`; ``[recorded]``, ``[network]``, ``[fleet]`` and ``[platoons]``
are parsed by the rooms that own them, which this module finds by name
(:mod:`sim.config.tables`: no import of a room above, each loaded when a config has its table).
"""
from __future__ import annotations

import copy
import hashlib
import json
import tomllib
from dataclasses import replace, dataclass, field
from pathlib import Path
from collections.abc import Mapping
from typing import Any

from sim.config.tables import TABLES, table_parser
from sim.config.specs import (  # the parts, re-exported (__all__): sim.config.experiment is where users import them from
    PROFILE_KINDS,
    MAX_SAMPLES_PER_RUN,
    MIN_STEP_LENGTH,
    MAX_STEP_LENGTH,
    MAX_NAME_LENGTH,
    SPEED_KEYS,
    ConfigError,
    ProfileSpec,
    VehicleClass,
    VehicleSpec,
    name_problem,
    ConfigReader,
    check_name,
    name_list,
    parse_class,
    parse_profile,
    positive_number,
    type_name,
)

EXTRA_TABLES = ("model", "federated", "replay", "report", "plugins", "methods")

__all__ = ["PROFILE_KINDS", "MAX_SAMPLES_PER_RUN", "MIN_STEP_LENGTH", "MAX_NAME_LENGTH", "SPEED_KEYS", "EXTRA_TABLES",
           "ConfigError", "ProfileSpec", "VehicleClass", "VehicleSpec", "ExperimentConfig", "load_config", "parse_config",
           "name_problem"]


@dataclass(frozen=True)
class ExperimentConfig:
    """A parsed experiment; ``name`` is the file stem (or :func:`parse_config`'s name), ``config_hash``
    a sha256 of its content.

    ``sim_hash``: a sha256 of the simulation part only (every table but ``model``,
    ``federated``, ``replay`` and ``description``, plus csv profile bytes): what the datasets
    depend on, recorded in their manifest so that stale data are refused.
    """

    name: str
    path: Path
    seed: int
    step_length: float
    profiles: dict[str, ProfileSpec]
    classes: dict[str, VehicleClass]
    vehicles: dict[str, VehicleSpec]
    test: tuple[str, ...]
    extra: dict[str, dict[str, Any]] = field(default_factory=dict)
    config_hash: str = ""
    description: str = ""
    recorded: Any = None  # sim.recorded.spec.RecordedSpec of a [recorded] experiment: profiles/classes/vehicles/test are empty
    platoons: dict[str, tuple[str, ...]] = field(default_factory=dict)  # sim.datasets.fleet: name -> followers, front first
    fleet: Any = None  # sim.datasets.fleet.FleetInfo when the vehicles were drawn from a [fleet]
    sim_hash: str = ""
    network: Any = None  # sim.traffic.spec.NetworkSpec of a [network] experiment: profiles/vehicles/test are empty

    @property
    def segment_data(self) -> bool:
        """Whether its datasets are stretches behind leaders it does not script: recorded files
        (``[recorded]``) or the AVs of a SUMO network (``[network]``), not runs behind leader profiles."""
        return self.recorded is not None or self.network is not None

    def vehicle_class(self, vehicle: str) -> VehicleClass:
        return self.classes[self.vehicles[vehicle].class_name]

    def pairs(self) -> list[tuple[str, str, tuple[str, ...]]]:
        """Every (vehicle, scenario, roles) to simulate, roles ⊆ ("train", "test"), in config order."""
        out = []
        for vname, spec in self.vehicles.items():
            scenarios = list(dict.fromkeys([*spec.train, *self.test]))
            for scenario in scenarios:
                roles = tuple(r for r, names in (("train", spec.train), ("test", self.test)) if scenario in names)
                out.append((vname, scenario, roles))
        return out


def load_config(path: str | Path) -> ExperimentConfig:
    """Parse and validate one experiment file (see docs/ARCHITECTURE.md); its name is the file stem."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror or exc}") from None
    try:
        raw = tomllib.loads(data.decode("utf-8-sig"))  # a BOM (Windows editors write one) is dropped
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return _parse(raw, ConfigReader(path), path.stem, path)


def parse_config(source: str | Mapping[str, Any], name: str = "experiment",
                 base_dir: str | Path | None = None) -> ExperimentConfig:
    """Parse and validate a config given as TOML text or as a dict (what ``tomllib.loads`` gives).

    The same parser as :func:`load_config`: a file's text parsed here with ``base_dir`` =
    the file's folder gives the same config and ``config_hash`` as loading the file, but
    for ``name`` (the experiment's name, default "experiment") and ``path``, which is
    ``<config NAME>`` (what error messages name). Relative csv profile and recorded file
    paths resolve against ``base_dir`` (default: the working directory). A dict is
    deep-copied; its values hash as given (``1`` and ``1.0`` differ, as in TOML).
    """
    problem = name_problem(name)
    if problem:
        raise ConfigError(f"config name {name!r}: {problem}")
    label = Path(f"<config {name}>")
    if isinstance(source, str):
        try:
            raw = tomllib.loads(source.removeprefix("\ufeff"))
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{label}: not valid TOML: {exc}") from None
    elif isinstance(source, Mapping):
        raw = copy.deepcopy(dict(source))
    else:
        raise TypeError(f"parse_config takes TOML text or a dict, got {type(source).__name__} "
                        "(a file: sim.config.experiment.load_config(path))")
    base = Path.cwd() if base_dir is None else Path(base_dir)
    return _parse(raw, ConfigReader(label, base_dir=base), name, label)


def _parse(raw: dict, r: ConfigReader, exp_name: str, path: Path) -> ExperimentConfig:
    """The config of parsed TOML ``raw``: every check, the fleet expansion and the hashes."""
    top = {"seed", "step_length", "test", "profiles", "classes", "vehicles", "description", *TABLES, *EXTRA_TABLES}
    r.check_keys(raw, top, "")
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise r.fail("seed", f"must be an integer >= 0, got {seed!r}")
    step_length = positive_number(r, r.number(raw.get("step_length", 0.1), "step_length"), "step_length")
    if step_length > MAX_STEP_LENGTH:
        raise r.fail("step_length", f"must be <= {MAX_STEP_LENGTH:g} s, got {step_length}")
    if step_length < MIN_STEP_LENGTH:
        raise r.fail("step_length", f"must be >= {MIN_STEP_LENGTH} s (SUMO's time resolution), got {step_length}")
    if abs(step_length / MIN_STEP_LENGTH - round(step_length / MIN_STEP_LENGTH)) > 1e-6:
        raise r.fail("step_length", f"must be a whole number of milliseconds (SUMO's time resolution), got {step_length}")
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise r.fail("description", f"must be a string, got {type_name(description)}")

    extra = {key: r.table(raw, key) for key in EXTRA_TABLES if key in raw}
    if "recorded" in raw:
        recorded = table_parser("recorded")(r, raw, step_length)
        files = recorded.files()
        return ExperimentConfig(name=exp_name, path=path, seed=seed, step_length=step_length, profiles={},
                                classes={}, vehicles={}, test=(), extra=extra,
                                config_hash=_config_hash(raw, {}, files), description=description,
                                recorded=recorded, sim_hash=_config_hash(_sim_part(raw), {}, files))
    if "network" in raw:
        return _parse_network_experiment(raw, r, exp_name, path, seed, step_length, description, extra)
    for key in ("profiles", "classes", "vehicles"):
        if key != "profiles" and "fleet" in raw and key not in raw:
            continue  # a [fleet] draws them (sim.datasets.fleet)
        if key not in raw:
            raise r.fail(key, "missing")
        if not r.table(raw, key):
            raise r.fail(key, "must define at least one entry")
    for key in ("profiles", "classes", "vehicles"):
        for name in raw.get(key, {}):
            check_name(r, key, name)
    profiles = {n: parse_profile(r, n, v) for n, v in raw["profiles"].items()}
    for name, spec in profiles.items():
        if spec.duration is None:
            continue
        samples = spec.duration / step_length
        if round(samples) < 2:
            raise r.fail(f"profiles.{name}.duration", f"{spec.duration} s gives {round(samples)} "
                         f"sample(s) at step_length {step_length} s; need at least 2 samples")
        if samples > MAX_SAMPLES_PER_RUN:
            raise r.fail(f"profiles.{name}.duration", f"{spec.duration:g} s gives {samples:.3g} samples at step_length "
                         f"{step_length} s, above the limit of {MAX_SAMPLES_PER_RUN} samples per run")
    classes = {n: parse_class(r, n, v) for n, v in raw.get("classes", {}).items()}
    vehicles: dict[str, VehicleSpec] = {}
    for name, v in raw.get("vehicles", {}).items():
        prefix = f"vehicles.{name}"
        if not isinstance(v, dict):
            raise r.fail(prefix, f"must be a table, got {type_name(v)}")
        r.check_keys(v, {"class", "train"}, prefix)
        cls = v.get("class")
        if cls not in classes:
            raise r.fail(f"{prefix}.class", f"class {cls!r} is not defined under [classes] (defined: {', '.join(classes)})")
        train = name_list(r, v.get("train"), f"{prefix}.train", profiles, allow_empty=False)
        vehicles[name] = VehicleSpec(name=name, class_name=cls, train=train)
    test = name_list(r, raw.get("test", []), "test", profiles, allow_empty=True)
    fleet = platoons = None
    if "fleet" in raw or "platoons" in raw:
        if "fleet" in raw:
            fleet = table_parser("fleet")(r, r.table(raw, "fleet"), profiles, classes, vehicles, step_length, test)
        platoons = table_parser("platoons")(r, raw.get("platoons", {}), vehicles, classes)
    return ExperimentConfig(name=exp_name, path=path, seed=seed, step_length=step_length,
                            profiles=profiles, classes=classes, vehicles=vehicles, test=test,
                            extra=extra, config_hash=_config_hash(raw, profiles), description=description,
                            platoons=platoons or {}, fleet=fleet, sim_hash=_config_hash(_sim_part(raw), profiles))


def _parse_network_experiment(raw: dict, r: ConfigReader, exp_name: str, path: Path, seed: int, step_length: float,
                              description: str, extra: dict) -> ExperimentConfig:
    """An experiment on a SUMO network (``[network]``, parsed by :mod:`sim.traffic.spec`): its classes and the
    network, no profiles."""
    mixed = [k for k in ("profiles", "vehicles", "test", "fleet", "platoons", "recorded") if k in raw]
    if mixed:
        raise r.fail("network", f"an experiment on a SUMO network has no {', '.join(mixed)} "
                                "(its vehicles are the network's, its AVs the vTypes of network.avs)")
    classes_raw = r.table(raw, "classes") if "classes" in raw else {}
    for name in classes_raw:
        check_name(r, "classes", name)
    classes, resolved = {}, {}
    for n, v in classes_raw.items():
        if isinstance(v, dict) and "calibrated" in v:
            classes[n] = _calibrated_class(r, n, v)
            resolved[n] = {**v, **classes[n].as_dict()}  # the law's numbers go into the hashes
        else:
            classes[n] = parse_class(r, n, v)
    network = table_parser("network")(r, r.table(raw, "network"), classes, step_length)
    files = network.files()
    hashed = {**raw, "classes": {**classes_raw, **resolved}} if resolved else raw
    return ExperimentConfig(name=exp_name, path=path, seed=seed, step_length=step_length, profiles={},
                            classes=classes, vehicles={}, test=(), extra=extra,
                            config_hash=_config_hash(hashed, {}, files), description=description,
                            network=network, sim_hash=_config_hash(_sim_part(hashed), {}, files))


def _calibrated_class(r: ConfigReader, name: str, raw: dict) -> VehicleClass:
    """``[classes.<name>] calibrated = "<experiment>", car = "<car>"``: that car's Eq. 1-2 law as calibrated by a
    trained ``[recorded]`` experiment (``$DRIVEFED_RESULTS/<experiment>/metrics.json``), read at load time."""
    from sim.base.paths import results_dir
    from sim.config.calibrated import classes_from_metrics

    prefix = f"classes.{name}"
    r.check_keys(raw, {"calibrated", "car"}, prefix)
    experiment, car = raw.get("calibrated"), raw.get("car")
    for key, value in (("calibrated", experiment), ("car", car)):
        if not isinstance(value, str) or not value:
            raise r.fail(f"{prefix}.{key}", f"must name {'a trained [recorded] experiment' if key == 'calibrated' else 'one of its cars'}, "
                                            f"got {type_name(value)} {value!r}")
    metrics = results_dir() / experiment / "metrics.json"
    try:
        cars = classes_from_metrics(metrics)
    except ConfigError as exc:
        raise r.fail(f"{prefix}.calibrated", str(exc)) from None
    if car not in cars:
        raise r.fail(f"{prefix}.car", f"{experiment} calibrated no car {car!r} (its cars: {', '.join(sorted(cars))})")
    return replace(cars[car], name=name)


def _sim_part(raw: dict) -> dict:
    """The tables that decide the datasets: everything but [model], [federated], [replay], [report], the description
    and ``fleet.allow_large`` (a permission, not a parameter)."""
    part = {k: v for k, v in raw.items() if k not in (*EXTRA_TABLES, "description")}
    if isinstance(part.get("fleet"), dict) and "allow_large" in part["fleet"]:
        part["fleet"] = {k: v for k, v in part["fleet"].items() if k != "allow_large"}
    return part


def _config_hash(raw: dict, profiles: dict[str, ProfileSpec], files: tuple[Path, ...] = ()) -> str:
    """sha256 of the parsed config (canonical JSON) plus the bytes of every csv profile and every file a table reads
    (a recorded file, a SUMO network's files), in that order."""
    h = hashlib.sha256(json.dumps(raw, sort_keys=True, default=str).encode())
    for name in sorted(profiles):
        if profiles[name].kind == "csv":
            h.update(Path(profiles[name].get("path")).read_bytes())
    for p in files:
        h.update(Path(p).read_bytes())
    return h.hexdigest()
