"""Experiment configs: parse and validate a TOML file (or TOML text, or a dict) into frozen dataclasses.

The layout is the contract of docs/ARCHITECTURE.md. Every error is a
:class:`ConfigError` whose message names the file and the dotted key, e.g.
``scenarios/x.toml: classes.acc.tau: must be > 0, got -1.0``. The tables ``model``,
``federated`` and ``replay`` belong to ``federated.config`` and are kept raw in
:attr:`ExperimentConfig.extra`.
"""
from __future__ import annotations

import copy
import hashlib
import json
import tomllib
from dataclasses import replace, dataclass, field
from dataclasses import fields as dataclass_fields
from pathlib import Path
from collections.abc import Mapping
from typing import Any


from sim.recorded.cleaning import IMPOSSIBLE, Cleaning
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
    RecordedSpec,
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
RECORDED_FORMATS = ("openacc", "pairs")
RECORDED_STEP = {"openacc": 0.1}  # s, the recording's sampling period, for formats that fix it
# format = "pairs": drivefed name -> required?, of [recorded.columns]
PAIRS_COLUMNS = {"time": True, "vehicle": True, "speed": True, "leader_speed": True, "gap": True,
                 "run": False, "accel": False, "leader_accel": False, "setting": False}
# [recorded.units]: quantity -> {unit: factor to SI}, the SI unit first
PAIRS_UNITS = {"time": {"s": 1.0, "ms": 0.001},
               "speed": {"m/s": 1.0, "km/h": 1 / 3.6, "mph": 0.44704, "ft/s": 0.3048},
               "gap": {"m": 1.0, "ft": 0.3048},
               "accel": {"m/s^2": 1.0, "ft/s^2": 0.3048}}

__all__ = ["PROFILE_KINDS", "MAX_SAMPLES_PER_RUN", "MIN_STEP_LENGTH", "MAX_NAME_LENGTH", "SPEED_KEYS", "EXTRA_TABLES",
           "RECORDED_FORMATS", "PAIRS_COLUMNS", "PAIRS_UNITS", "ConfigError", "ProfileSpec", "VehicleClass", "VehicleSpec", "RecordedSpec",
           "ExperimentConfig", "load_config", "parse_config", "name_problem", "recorded_stem"]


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
    recorded: RecordedSpec | None = None  # set: profiles/classes/vehicles/test are empty
    platoons: dict[str, tuple[str, ...]] = field(default_factory=dict)  # sim.config.fleet: name -> followers, front first
    fleet: Any = None  # sim.config.fleet.FleetInfo when the vehicles were drawn from a [fleet]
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
    top = {"seed", "step_length", "test", "profiles", "classes", "vehicles", "description", "recorded", "platoons",
           "fleet", "network", *EXTRA_TABLES}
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
        recorded = _parse_recorded(r, raw, step_length)
        return ExperimentConfig(name=exp_name, path=path, seed=seed, step_length=step_length, profiles={},
                                classes={}, vehicles={}, test=(), extra=extra,
                                config_hash=_config_hash(raw, {}, recorded), description=description,
                                recorded=recorded, sim_hash=_config_hash(_sim_part(raw), {}, recorded))
    if "network" in raw:
        return _parse_network_experiment(raw, r, exp_name, path, seed, step_length, description, extra)
    for key in ("profiles", "classes", "vehicles"):
        if key != "profiles" and "fleet" in raw and key not in raw:
            continue  # a [fleet] draws them (sim.config.fleet)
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
        from sim.config.fleet import expand_fleet, parse_platoons
        if "fleet" in raw:
            fleet = expand_fleet(r, r.table(raw, "fleet"), profiles, classes, vehicles, step_length, test)
        platoons = parse_platoons(r, raw.get("platoons", {}), vehicles, classes)
    return ExperimentConfig(name=exp_name, path=path, seed=seed, step_length=step_length,
                            profiles=profiles, classes=classes, vehicles=vehicles, test=test,
                            extra=extra, config_hash=_config_hash(raw, profiles), description=description,
                            platoons=platoons or {}, fleet=fleet, sim_hash=_config_hash(_sim_part(raw), profiles))


def _parse_network_experiment(raw: dict, r: ConfigReader, exp_name: str, path: Path, seed: int, step_length: float,
                              description: str, extra: dict) -> ExperimentConfig:
    """An experiment on a SUMO network (``[network]``, :mod:`sim.traffic`): its classes and the network, no profiles."""
    from sim.traffic.spec import parse_network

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
    network = parse_network(r, r.table(raw, "network"), classes, step_length)
    files = network.files()
    hashed = {**raw, "classes": {**classes_raw, **resolved}} if resolved else raw
    return ExperimentConfig(name=exp_name, path=path, seed=seed, step_length=step_length, profiles={},
                            classes=classes, vehicles={}, test=(), extra=extra,
                            config_hash=_config_hash(hashed, {}, files=files), description=description,
                            network=network, sim_hash=_config_hash(_sim_part(hashed), {}, files=files))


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


def _parse_recorded(r: ConfigReader, raw: dict, step_length: float) -> RecordedSpec:
    """``[recorded]``: format, train/test file lists (relative to the config), optional vehicles."""
    mixed = [k for k in ("profiles", "classes", "vehicles", "test", "fleet", "platoons") if k in raw]
    if mixed:
        raise r.fail("recorded", f"an experiment on recorded data has no {', '.join(mixed)} "
                                 f"(its vehicles are the recorded cars, its scenarios the files; put test files in recorded.test)")
    rec = r.table(raw, "recorded")
    fmt = rec.get("format")
    if fmt not in RECORDED_FORMATS:
        raise r.fail("recorded.format", f"must be one of {', '.join(RECORDED_FORMATS)}, got {fmt!r}")
    pairs_keys = {"columns", "units", "resample"}
    cleaning = _parse_cleaning(r, rec)
    if fmt != "pairs":
        given = sorted(pairs_keys & set(rec))
        if given:
            raise r.fail(f"recorded.{given[0]}", f'only with format = "pairs" (the {fmt} layout names its own columns)')
    r.check_keys(rec, {"format", "train", "test", "vehicles", "cleaning"} | (pairs_keys if fmt == "pairs" else set()), "recorded")
    if fmt in RECORDED_STEP and abs(step_length - RECORDED_STEP[fmt]) > 1e-12:
        raise r.fail("step_length", f"must be {RECORDED_STEP[fmt]} s (the {fmt} recording's step), got {step_length}")
    files: dict[str, tuple[Path, ...]] = {}
    for role in ("train", "test"):
        key = f"recorded.{role}"
        value = rec.get(role, [] if role == "test" else None)
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise r.fail(key, f"must be a list of file paths, got {type_name(value)} {value!r}")
        if role == "train" and not value:
            raise r.fail(key, "must name at least one file")
        paths = []
        for i, v in enumerate(value):
            p = Path(v)
            p = p if p.is_absolute() else r.base_dir / p
            if not p.is_file():
                raise r.fail(f"{key}[{i}]", f"file not found: {p}")
            paths.append(p)
        files[role] = tuple(paths)
    stems = [recorded_stem(p) for p in (*files["train"], *files["test"])]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        where = "recorded.test" if set(dup) & {recorded_stem(p) for p in files["test"]} else "recorded.train"
        raise r.fail(where, f"names file(s) {dup} twice (a file is either training or test data, once)")
    vehicles = rec.get("vehicles")
    if vehicles is not None:
        if not isinstance(vehicles, list) or not vehicles or not all(isinstance(v, str) and v for v in vehicles):
            raise r.fail("recorded.vehicles", f"must be a non-empty list of car names, got {vehicles!r}")
        if len(set(vehicles)) != len(vehicles):
            raise r.fail("recorded.vehicles", f"names a car twice: {vehicles}")
        vehicles = tuple(vehicles)
    if fmt != "pairs":
        return RecordedSpec(format=fmt, train=files["train"], test=files["test"], vehicles=vehicles, cleaning=cleaning)
    columns, units, resample = _parse_pairs_layout(r, rec)
    return RecordedSpec(format=fmt, train=files["train"], test=files["test"], vehicles=vehicles,
                        columns=columns, units=units, resample=resample, cleaning=cleaning)


def _parse_cleaning(r: ConfigReader, rec: dict) -> tuple[tuple[str, float | str | bool], ...]:
    """``[recorded.cleaning]``: overrides of :class:`sim.recorded.cleaning.Cleaning` (s and m, ``inf`` turns a mask
    rule off; ``impossible`` one of :data:`sim.recorded.cleaning.IMPOSSIBLE`, ``units_check`` true or false)."""
    if "cleaning" not in rec:
        return ()
    table = r.table(rec, "recorded.cleaning")
    fields = {f.name for f in dataclass_fields(Cleaning)}
    r.check_keys(table, fields, "recorded.cleaning")
    out = []
    for key, value in table.items():
        where = f"recorded.cleaning.{key}"
        if key == "units_check":
            if not isinstance(value, bool):
                raise r.fail(where, f"must be true or false, got {type_name(value)} {value!r}")
            out.append((key, value))
            continue
        if key == "impossible":
            if value not in IMPOSSIBLE:
                raise r.fail(where, f"must be one of {' | '.join(map(repr, IMPOSSIBLE))}, got {type_name(value)} {value!r}")
            out.append((key, value))
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
            raise r.fail(where, f"must be a number, got {type_name(value)} {value!r}")
        value = float(value)
        if value < 0 or (key == "drift_window" and value <= 0) or (key in ("max_fill", "min_length", "drift_window")
                                                                  and value == float("inf")):
            raise r.fail(where, f"must be {'> 0' if key == 'drift_window' else '>= 0'}"
                                f"{'' if key.endswith('tolerance') else ' and finite'}, got {value}")
        out.append((key, value))
    return tuple(sorted(out))


def _parse_pairs_layout(r: ConfigReader, rec: dict) -> tuple[tuple[tuple[str, str], ...], tuple[tuple[str, str], ...], bool]:
    """``[recorded.columns]``, ``[recorded.units]`` and ``resample`` of a ``format = "pairs"`` table."""
    cols = r.table(rec, "recorded.columns")
    r.check_keys(cols, PAIRS_COLUMNS, "recorded.columns")
    lack = [k for k, required in PAIRS_COLUMNS.items() if required and k not in cols]
    if lack:
        raise r.fail(f"recorded.columns.{lack[0]}", f"missing: name the file's column for {', '.join(lack)} "
                                                    f"(required: {', '.join(k for k, q in PAIRS_COLUMNS.items() if q)})")
    for key, value in cols.items():
        if not isinstance(value, str) or not value.strip() or value != value.strip() or "," in value:
            raise r.fail(f"recorded.columns.{key}", f"must be a column name (a non-empty string without commas "
                                                    f"or surrounding spaces), got {type_name(value)} {value!r}")
    by_column: dict[str, list[str]] = {}
    for key, value in cols.items():
        by_column.setdefault(value, []).append(key)
    for value, keys in by_column.items():
        if len(keys) > 1:
            raise r.fail(f"recorded.columns.{keys[1]}", f"column {value!r} is also {keys[0]}'s (one column per quantity)")
    units = rec.get("units", {})
    if not isinstance(units, dict):
        raise r.fail("recorded.units", f"must be a table, got {type_name(units)}")
    r.check_keys(units, PAIRS_UNITS, "recorded.units")
    for key, value in units.items():
        if value not in PAIRS_UNITS[key]:
            raise r.fail(f"recorded.units.{key}", f"must be one of {' | '.join(PAIRS_UNITS[key])}, got {value!r}")
    resample = rec.get("resample", False)
    if not isinstance(resample, bool):
        raise r.fail("recorded.resample", f"must be true or false, got {type_name(resample)} {resample!r}")
    order = list(PAIRS_COLUMNS)
    return (tuple(sorted(cols.items(), key=lambda kv: order.index(kv[0]))), tuple(sorted(units.items())), resample)


def recorded_stem(path: Path) -> str:
    """A recorded file's scenario key: its name without ``.gz`` and ``.csv``."""
    name = path.name
    for suffix in (".csv.gz", ".csv"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def _sim_part(raw: dict) -> dict:
    """The tables that decide the datasets: everything but [model], [federated], [replay], [report], the description
    and ``fleet.allow_large`` (a permission, not a parameter)."""
    part = {k: v for k, v in raw.items() if k not in (*EXTRA_TABLES, "description")}
    if isinstance(part.get("fleet"), dict) and "allow_large" in part["fleet"]:
        part["fleet"] = {k: v for k, v in part["fleet"].items() if k != "allow_large"}
    return part


def _config_hash(raw: dict, profiles: dict[str, ProfileSpec], recorded: RecordedSpec | None = None,
                 files: tuple[Path, ...] = ()) -> str:
    """sha256 of the parsed config (canonical JSON) plus the bytes of every csv profile / recorded / network file it reads."""
    h = hashlib.sha256(json.dumps(raw, sort_keys=True, default=str).encode())
    for name in sorted(profiles):
        if profiles[name].kind == "csv":
            h.update(Path(profiles[name].get("path")).read_bytes())
    if recorded is not None:
        for p in (*recorded.train, *recorded.test):
            h.update(Path(p).read_bytes())
    for p in files:
        h.update(Path(p).read_bytes())
    return h.hexdigest()
