"""Load one experiment's datasets (results/<exp>/data) and validate them.

Schema (docs/ARCHITECTURE.md): ``<vehicle>__<scenario>.csv`` with a header whose first
columns are ``time, leader_speed, leader_accel, speed, accel, gap`` (optionally followed
by ``leader_pos, pos``), SI units, one row per step; ``manifest.json`` lists every file
with its vehicle, scenario, role(s) and row count. A recorded experiment (``sim.recorded.importer``)
may hold several segments of one (vehicle, scenario): files ``<vehicle>__<scenario>~s<k>.csv``
whose manifest entries say ``"segment": k, "segments": n``; they are read as separate
trajectories keyed ``<scenario>~s<k>`` and grouped back by :meth:`VehicleData.segments`; an entry's
``run`` (a recorded file holding several runs) is the trace's ``run``, and :meth:`VehicleData.recordings`
groups by recording (file and run), what the training folds hold out (:mod:`federated.model.folds`).
Every problem is a :class:`DataError`
naming the file and, for values, the line (1-based, the header is line 1) and column.
Files are UTF-8; a leading BOM (Excel writes one) is accepted.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.base.text import read_utf8
from sim.datasets.trace import Trace
from sim.recorded.cleaning import MAX_SPEED

REQUIRED_COLUMNS = ("time", "leader_speed", "leader_accel", "speed", "accel", "gap")
OPTIONAL_COLUMNS = ("leader_pos", "pos")


class DataError(ValueError):
    """A dataset or manifest is missing or malformed; the message says which and where."""


@dataclass(frozen=True)
class VehicleData:
    """A vehicle's own datasets: training and test trajectories by key.

    The key is the scenario name, or ``<scenario>~s<k>`` for segment k of a multi-segment
    recorded pair; ``Trace.scenario`` is always the scenario (the file stem).
    """

    vehicle: str
    class_name: str
    train: dict[str, Trace]
    test: dict[str, Trace]

    def train_trajectories(self) -> list[Trace]:
        """The training trajectories in key order: the order every per-car fit and the training arrays read them."""
        return [self.train[k] for k in sorted(self.train)]

    def segments(self, role: str) -> dict[str, list[Trace]]:
        """scenario → its trajectories of ``role`` ("train" | "test"), in segment order."""
        out: dict[str, list[Trace]] = {}
        for traj in sorted(getattr(self, role).values(), key=lambda t: (t.scenario, t.segment)):
            out.setdefault(traj.scenario, []).append(traj)
        return out

    def recordings(self, role: str) -> dict[str, list[Trace]]:
        """recording → its trajectories of ``role``, in segment order: as :meth:`segments`, but a file
        holding several runs gives one recording per run (``Trace.recording``: ``<scenario>/<run>``)."""
        out: dict[str, list[Trace]] = {}
        for traj in sorted(getattr(self, role).values(), key=lambda t: (t.recording, t.segment)):
            out.setdefault(traj.recording, []).append(traj)
        return out


@dataclass(frozen=True)
class ExperimentData:
    experiment: str
    step_length: float
    manifest: dict
    vehicles: dict[str, VehicleData]

    @property
    def has_test(self) -> bool:
        """Whether any vehicle has a test trajectory (``test = []``: nothing to score)."""
        return any(vd.test for vd in self.vehicles.values())


def read_trajectory(path: Path, vehicle: str, scenario: str, step_length: float, expected_rows: int | None = None,
                    segment: int = 0) -> Trace:
    """Parse and validate one CSV file."""
    path = Path(path)
    text = _read_text(path, "dataset file")
    lines = text.splitlines()
    if not lines:
        raise DataError(f"{path}: empty file (no header)")
    header = [c.strip() for c in lines[0].split(",")]
    if tuple(header[: len(REQUIRED_COLUMNS)]) != REQUIRED_COLUMNS:
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        detail = f"missing columns {missing}" if missing else "columns out of order"
        raise DataError(f"{path}: line 1: header {header} does not start with {list(REQUIRED_COLUMNS)} ({detail})")
    unknown = [c for c in header[len(REQUIRED_COLUMNS):] if c not in OPTIONAL_COLUMNS]
    if unknown:
        raise DataError(f"{path}: line 1: unexpected columns {unknown} (allowed after the required ones: {list(OPTIONAL_COLUMNS)})")
    rows = lines[1:]
    while rows and not rows[-1].strip():
        rows.pop()
    if len(rows) < 2:
        raise DataError(f"{path}: needs at least 2 data rows, has {len(rows)}")
    values = np.empty((len(rows), len(header)))
    for i, line in enumerate(rows):
        cells = line.split(",")
        if len(cells) != len(header):
            raise DataError(f"{path}: line {i + 2}: {len(cells)} values, header has {len(header)}")
        for j, cell in enumerate(cells):
            try:
                values[i, j] = float(cell)
            except ValueError:
                raise DataError(f"{path}: line {i + 2}, column {header[j]!r}: not a number: {cell.strip()!r}") from None
    bad = ~np.isfinite(values)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise DataError(f"{path}: line {i + 2}, column {header[j]!r}: {values[i, j]} (NaN/inf not allowed)")
    if expected_rows is not None and expected_rows != len(rows):
        raise DataError(f"{path}: {len(rows)} data rows, manifest.json says {expected_rows}")
    col = {name: values[:, j].copy() for j, name in enumerate(header)}
    steps = np.diff(col["time"])
    off = np.flatnonzero(np.abs(steps - step_length) > 1e-6 * max(1.0, step_length))
    if off.size:
        i = int(off[0]) + 1
        raise DataError(f"{path}: line {i + 2}, column 'time': step {steps[i - 1]:g} s, expected {step_length:g} s")
    for name in ("speed", "leader_speed"):
        neg = np.flatnonzero(col[name] < 0)
        if neg.size:
            raise DataError(f"{path}: line {int(neg[0]) + 2}, column {name!r}: negative speed {col[name][neg[0]]}")
        fast = np.flatnonzero(col[name] > MAX_SPEED)
        if fast.size:
            raise DataError(f"{path}: line {int(fast[0]) + 2}, column {name!r}: speed {col[name][fast[0]]:g} m/s is above "
                            f"{MAX_SPEED:g} m/s, no car's")
    return Trace(vehicle, scenario, step_length, col["time"], col["leader_speed"], col["leader_accel"],
                 col["speed"], col["accel"], col["gap"], segment)


def _read_text(path: Path, what: str) -> str:
    """A file's UTF-8 text (a leading BOM dropped); a DataError names the file and, for bad bytes, the line."""
    return read_utf8(path, DataError, what=what, missing=f"{what} missing (run `make scenarios` for this experiment)")


def _check_manifest(manifest: object, mpath: Path) -> dict:
    """The manifest's schema (the keys this reader uses); a DataError names the file and the key."""
    def fail(key: str, message: str) -> DataError:
        return DataError(f"{mpath}: {key}: {message}")

    def kind(value: object) -> str:
        return type(value).__name__

    if not isinstance(manifest, dict):
        raise DataError(f"{mpath}: must be a JSON object, got {kind(manifest)}")
    for key in ("experiment", "step_length", "vehicles", "files"):
        if key not in manifest:
            raise fail(key, "missing")
    if not isinstance(manifest["experiment"], str):
        raise fail("experiment", f"must be a string, got {kind(manifest['experiment'])}")
    dt = manifest["step_length"]
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
        raise fail("step_length", f"must be a number > 0 (s), got {dt!r}")
    for key in ("vehicles", "files"):
        if not isinstance(manifest[key], dict):
            raise fail(key, f"must be an object, got {kind(manifest[key])}")
    for name, spec in manifest["vehicles"].items():
        if not isinstance(spec, dict):
            raise fail(f"vehicles.{name}", f"must be an object, got {kind(spec)}")
        if not isinstance(spec.get("class", ""), str):
            raise fail(f"vehicles.{name}.class", f"must be a string, got {kind(spec['class'])}")
        for role in ("train", "test"):
            names = spec.get(role, [])
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise fail(f"vehicles.{name}.{role}", f"must be a list of scenario names, got {names!r}")
    for fname, entry in manifest["files"].items():
        where = f"files.{fname}"
        if not isinstance(entry, dict):
            raise fail(where, f"must be an object, got {kind(entry)}")
        for key in ("vehicle", "scenario"):
            value = entry.get(key)
            if not isinstance(value, str) or not value or "/" in value or "\\" in value or value.startswith("."):
                raise fail(f"{where}.{key}", f"must be a plain name, got {value!r}")
        rows = entry.get("rows")
        if rows is not None and (isinstance(rows, bool) or not isinstance(rows, int) or rows < 0):
            raise fail(f"{where}.rows", f"must be an integer >= 0, got {rows!r}")
    return manifest


def _roles(entry: dict, where: str) -> set[str]:
    role = entry.get("roles", entry.get("role"))
    roles = {role} if isinstance(role, str) else set(role) if isinstance(role, list) else None
    if not roles or not roles <= {"train", "test"}:
        raise DataError(f"{where}: role must be 'train', 'test' or a list of them, got {role!r}")
    return roles


def _segment(entry: dict, where: str) -> tuple[int, str]:
    """(segment index, file-name suffix): (0, "") for a lone file, (k, "~s<k>") when ``segments`` > 1."""
    k, n = entry.get("segment", 0), entry.get("segments", 1)
    for name, value, lo in (("segment", k, 0), ("segments", n, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < lo:
            raise DataError(f"{where}.{name}: must be an integer >= {lo}, got {value!r}")
    if n > 1 and k >= n:
        raise DataError(f"{where}.segment: {k} is not below segments = {n}")
    return (k, f"~s{k}") if n > 1 else (0, "")


def load_experiment(data_dir: Path, experiment: str | None = None, vehicles: set[str] | None = None) -> ExperimentData:
    """Read ``manifest.json`` and every file it lists; validate everything.

    ``vehicles``: read only these vehicles' files (a federated node loads only its own: with
    the manifest's index kept per process, its load is O(its own files), not O(fleet)).
    """
    data_dir = Path(data_dir)
    mpath = data_dir / "manifest.json"
    manifest, by_vehicle = _indexed_manifest(str(mpath), _read_text(mpath, "manifest"))
    if experiment is not None and manifest["experiment"] != experiment:
        raise DataError(f"{mpath}: experiment is {manifest['experiment']!r}, expected {experiment!r}")
    if vehicles is not None and not vehicles <= set(manifest["vehicles"]):
        raise DataError(f"{mpath}: no vehicle(s) {sorted(vehicles - set(manifest['vehicles']))} in this experiment")
    dt = float(manifest["step_length"])
    out: dict[str, VehicleData] = {}
    for name, spec in manifest["vehicles"].items():
        if vehicles is not None and name not in vehicles:
            continue
        got: dict[str, dict[str, Trace]] = {"train": {}, "test": {}}
        for fname, entry, segment, key, roles in by_vehicle.get(name, ()):
            traj = _trace(data_dir, fname, entry, segment, dt)
            for role in roles:
                got[role][entry["scenario"] + key] = traj
        for role in ("train", "test"):
            for scenario in spec.get(role, []):
                if not any(t.scenario == scenario for t in got[role].values()):
                    raise DataError(f"{data_dir / f'{name}__{scenario}.csv'}: listed as {role} data of {name} but not in manifest files")
        if not got["train"]:
            raise DataError(f"{mpath}: vehicle {name!r} has no training data")
        out[name] = VehicleData(name, str(spec.get("class", "")), got["train"], got["test"])
    return ExperimentData(str(manifest["experiment"]), dt, manifest, out)


def read_segments(data_dir: Path, role: str) -> tuple[list[str], dict[str, dict[str, list[Trace]]]]:
    """(every vehicle of the manifest, {vehicle: {scenario: [its ``role`` segments in order]}}),
    reading only the files of that role (a replay reads the test files alone)."""
    data_dir = Path(data_dir)
    mpath = data_dir / "manifest.json"
    manifest, by_vehicle = _indexed_manifest(str(mpath), _read_text(mpath, "manifest"))
    dt = float(manifest["step_length"])
    out: dict[str, dict[str, list[Trace]]] = {}
    for name in sorted(by_vehicle):
        for fname, entry, segment, _, roles in by_vehicle[name]:
            if role in roles:
                out.setdefault(name, {}).setdefault(entry["scenario"], []).append(_trace(data_dir, fname, entry, segment, dt))
    for per_scenario in out.values():
        for segs in per_scenario.values():
            segs.sort(key=lambda t: t.segment)
    return sorted(manifest["vehicles"]), out


def _trace(data_dir: Path, fname: str, entry: dict, segment: int, dt: float) -> Trace:
    """One manifest file read as a Trace, with its entry's ``setting``, file time ``start`` (s) and ``run``."""
    traj = read_trajectory(data_dir / fname, entry["vehicle"], entry["scenario"], dt, entry.get("rows"), segment)
    setting, run = entry.get("setting"), entry.get("run")
    return dataclasses.replace(traj, setting=None if setting is None else str(setting),
                               start=float(entry.get("start", 0.0)), run=None if run is None else str(run))


# A Flower process hosting many nodes parses and checks a fleet's manifest once instead of once a
# node; keyed by the manifest's text, so a rewritten manifest is checked again.
@functools.lru_cache(maxsize=8)
def _indexed_manifest(mpath: str, text: str) -> tuple[dict, dict[str, list[tuple]]]:
    """The checked manifest and, per vehicle, its files in name order as (file name, entry, segment,
    key, roles); a DataError names the manifest and the entry."""
    try:
        manifest = _check_manifest(json.loads(text), mpath)
    except json.JSONDecodeError as exc:
        raise DataError(f"{mpath}: not valid JSON: {exc}") from None
    by_vehicle: dict[str, list[tuple]] = {}
    for fname, entry in sorted(manifest["files"].items()):
        where = f"{mpath}: files.{fname}"
        if not isinstance(entry, dict) or "vehicle" not in entry or "scenario" not in entry:
            raise DataError(f"{where}: needs 'vehicle', 'scenario', 'role', 'rows'")
        vehicle, scenario = entry["vehicle"], entry["scenario"]
        segment, key = _segment(entry, where)
        if fname != f"{vehicle}__{scenario}{key}.csv":
            raise DataError(f"{where}: file name does not match vehicle {vehicle!r}, scenario {scenario!r}"
                            + (f" and segment {segment}" if key else ""))
        if vehicle not in manifest["vehicles"]:
            raise DataError(f"{where}: vehicle {vehicle!r} not in the manifest's vehicles")
        by_vehicle.setdefault(vehicle, []).append((fname, entry, segment, key, sorted(_roles(entry, where))))
    return manifest, by_vehicle


def _changes(kind: str, old: dict, new: dict) -> list[str]:
    """'<kind>.<name> added/removed/changed' for two {name: description} maps."""
    out = [f"{kind}.{n} added" for n in new if n not in old]
    out += [f"{kind}.{n} removed" for n in old if n not in new]
    out += [f"{kind}.{n} changed" for n in new if n in old and old[n] != new[n]]
    return out


def _recorded_vehicle_changes(manifest: dict, cfg) -> list[str]:
    """``vehicles.<car> added/removed``: the cars of the datasets against those the config's recorded files give
    now (imported again, nothing written), or why the files no longer import."""
    from sim.config.experiment import ConfigError
    from sim.recorded.importer import load_recorded

    try:
        now = load_recorded(cfg).vehicles
    except ConfigError as exc:
        return [f"and the files no longer import ({exc})"]
    return _changes("vehicles", dict.fromkeys(manifest["vehicles"]), dict.fromkeys(now))


def check_fresh(data: ExperimentData, cfg, data_dir: Path) -> None:
    """Refuse datasets made from another version of the config's simulation part.

    ``cfg`` is the :class:`sim.config.experiment.ExperimentConfig`; the manifest's ``sim_hash`` must be
    ``cfg.sim_hash``. The DataError names the manifest, what changed and the command to rerun: the keys
    of the simulation part that changed (a simulated experiment's from the classes, vehicles and profiles
    its manifest lists; a recorded or network one's from the manifest's ``inputs``,
    :func:`sim.config.provenance.dataset_inputs`), the files whose content changed, and for a recorded
    experiment the cars its files give now that they did not, or no longer give.
    """
    m = data.manifest
    if m.get("sim_hash") == cfg.sim_hash:
        return
    if "sim_hash" not in m:
        what = ["the manifest has no sim_hash (written by an older drivefed)"]
    elif cfg.segment_data:
        from sim.config.provenance import dataset_inputs, input_changes

        what = input_changes(m["inputs"], dataset_inputs(cfg)) if isinstance(m.get("inputs"), dict) else []
        if cfg.recorded is not None:
            what += _recorded_vehicle_changes(m, cfg)
        what = what or ["the simulation part (a key restated with the value it had, or datasets written by an "
                        "older drivefed, which did not record what they were made from)"]
    else:
        what = [f"{key} changed" for key in ("seed", "step_length") if m.get(key) != getattr(cfg, key)]
        what += _changes("classes", m.get("classes", {}), {n: c.as_dict() for n, c in cfg.classes.items()})
        old_v = {n: {"class": v.get("class"), "train": list(v.get("train", []))} for n, v in m["vehicles"].items()}
        what += _changes("vehicles", old_v, {n: {"class": v.class_name, "train": list(v.train)}
                                             for n, v in cfg.vehicles.items()})
        old_test = next((list(v.get("test", [])) for v in m["vehicles"].values()), list(cfg.test))
        what += ["test changed"] if old_test != list(cfg.test) else []
        old_p = {n: {k: v for k, v in p.items() if k not in ("samples", "path")} for n, p in m.get("scenarios", {}).items()}
        what += _changes("profiles", old_p, {n: {k: v for k, v in p.as_dict().items() if k != "path"}
                                             for n, p in cfg.profiles.items()})
        what = what or ["the simulation part (e.g. a csv profile's file)"]
    raise DataError(f"{Path(data_dir) / 'manifest.json'}: stale datasets, made from another version of "
                    f"{cfg.path}: {', '.join(what)}; rerun `make scenarios CONFIG={cfg.path}`")
