"""The ``[recorded]`` table: an experiment on recorded car-following files instead of SUMO runs.

::

    [recorded]
    format = "openacc"           # or "pairs" (docs/own-data.md): which adapter reads the files
    train = ["data/a.csv", ...]  # paths relative to the config
    test = ["data/b.csv"]
    # vehicles = ["car1", ...]   # the cars to keep (default: every follower with training data)
    [recorded.cleaning]          # optional: overrides of sim.recorded.cleaning.Cleaning
    min_length = 20.0

``format = "pairs"`` adds ``[recorded.columns]`` (drivefed name = the file's column, :data:`PAIRS_COLUMNS`),
``[recorded.units]`` (:data:`PAIRS_UNITS`) and ``resample``. An experiment on recorded data has no
profiles, classes, vehicles, test, fleet or platoons: its vehicles are the recorded cars, its
scenarios the files. :func:`parse_recorded` is the parser ``sim.config.tables`` names; every
error is a :class:`~sim.config.specs.ConfigError` naming the file and the dotted key.
"""
from __future__ import annotations

from dataclasses import dataclass
from dataclasses import fields as dataclass_fields
from pathlib import Path

from sim.config.specs import ConfigReader, type_name
from sim.recorded.cleaning import IMPOSSIBLE, Cleaning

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


@dataclass(frozen=True)
class RecordedSpec:
    """``[recorded]``: datasets imported from recorded files instead of SUMO runs.

    ``train``/``test`` are resolved paths (relative ones are relative to the config);
    ``vehicles`` the car names to keep (None: every follower with training data).
    ``format = "pairs"`` only: ``columns`` (drivefed name, file column) pairs, ``units``
    (quantity, unit) pairs as given (missing quantities are SI), ``resample`` (linear
    interpolation onto the step grid when the data's sampling period differs).
    ``cleaning``: (field, value) pairs of :class:`sim.recorded.cleaning.Cleaning` given in
    ``[recorded.cleaning]`` (any format; the rest keep their defaults).
    """

    format: str
    train: tuple[Path, ...]
    test: tuple[Path, ...]
    vehicles: tuple[str, ...] | None = None
    columns: tuple[tuple[str, str], ...] = ()
    units: tuple[tuple[str, str], ...] = ()
    resample: bool = False
    cleaning: tuple[tuple[str, float | str | bool], ...] = ()  # [recorded.cleaning]: sim.recorded.cleaning.Cleaning fields overridden

    def files(self) -> tuple[Path, ...]:
        """Every file it reads, training files first (their bytes go into the config hash)."""
        return (*self.train, *self.test)

    def column(self, name: str) -> str | None:
        """The file column mapped to drivefed's ``name`` (None: not mapped)."""
        return dict(self.columns).get(name)

    def unit(self, quantity: str) -> str:
        """The unit of ``quantity`` (time, speed, gap, accel) in the files: the configured one, else SI."""
        return dict(self.units).get(quantity, {"time": "s", "speed": "m/s", "gap": "m", "accel": "m/s^2"}[quantity])



def parse_recorded(r: ConfigReader, raw: dict, step_length: float) -> RecordedSpec:
    """``[recorded]`` of the config ``raw``: format, train/test file lists (relative to the config), optional
    vehicles, the cleaning overrides and (``format = "pairs"``) the file layout; ``step_length`` in s."""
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
