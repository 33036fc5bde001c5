"""``[recorded] format = "pairs"``: your own car-following data, one CSV row per follower sample.

A file (``.csv`` or ``.csv.gz``) has a header row and one row per sample of a follower
behind its leader. ``[recorded.columns]`` maps drivefed's names to the file's columns:
``time`` (s), ``vehicle`` (the follower; a vehicle name of :func:`sim.config.experiment.name_problem`),
``speed``, ``leader_speed``, ``gap`` (bumper to bumper), and optionally ``run`` (rows of one
run are one recording; default: the whole file is one run), ``accel``, ``leader_accel``
(derived from the speeds when absent, :func:`sim.recorded.cleaning.segment_columns`), ``setting``
(the car's ACC headway setting on that row: short / medium / long, or S / M / L; an empty cell
is unknown). A car has one setting in a recording (a run) when every row of it that states one
states the same; when its rows state several the recording is "mixed" for it, and its setting
there is unknown (as in OpenACC's mixed tests, :mod:`sim.recorded.settings`). The file's
``settings`` in the manifest say the same over all its runs.
``[recorded.units]`` states non-SI units (``sim.recorded.spec.PAIRS_UNITS``: time in s or ms,
speeds, gaps, accelerations); values are converted to SI on reading. An empty cell is a
missing sample (the cleaning fills or splits it); a time cell may not be empty, nor a mapped
column empty in every row; any other text in a number column that is not a finite number
(``NA``, ``nan``) is refused. An impossible value (:func:`sim.recorded.cleaning.impossible_samples`)
is left to the cleaning to mask, unless ``[recorded.cleaning] impossible = "refuse"`` or it fills
more than half of its column (then the file is refused, naming the line). The file is read row
by row (:func:`sim.base.text.recorded_lines`), a recording of more than ``MAX_SAMPLES_PER_RUN``
rows refused at its first row over the limit.

The rows of one (run, vehicle) are a recording, in file order, time increasing. A time
step larger than 1.5 sampling periods splits it into pieces. The sampling period (the
median time step of the file) must be the config's ``step_length``, unless ``resample =
true``: each piece is then linearly interpolated onto the grid t₀ + k·step_length (a value
next to a missing one stays missing), and a step longer than the cleaning's ``max_fill``
splits too (an interpolation spans no more than the cleaning would fill). Each recording is then cleaned as every recorded
format is (:func:`sim.recorded.cleaning.clean_recording`). :func:`import_pairs` is the adapter of
:mod:`sim.recorded.importer`; everything after the reading is shared.

Refusals raise :class:`PairsError` (a ConfigError: exit 2) naming the file, the line and
the column.
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
from array import array
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sim.recorded.cleaning import (MOSTLY_IMPOSSIBLE, Cleaning, RecordedFile, Segment, clean_recording,
                                   impossible_reason, impossible_samples)
from sim.config.specs import MAX_SAMPLES_PER_RUN, MAX_STEP_LENGTH, MIN_STEP_LENGTH, ConfigError, name_problem
from sim.recorded.spec import PAIRS_UNITS, RecordedSpec, recorded_stem
from sim.base.text import recorded_lines
from sim.recorded.settings import SETTINGS, agreed, setting_of

NUMERIC = ("time", "speed", "leader_speed", "gap", "accel", "leader_accel")
UNIT_OF = {"time": "time", "speed": "speed", "leader_speed": "speed", "gap": "gap", "accel": "accel",
           "leader_accel": "accel"}
LEADER = "recorded leader"  # the format does not name the vehicle ahead
SPLIT = 1.5  # a time step above SPLIT sampling periods splits a recording


class PairsError(ConfigError):
    """A pairs file cannot be imported; the message names the file, the line and the column."""


def _fail(path: Path, message: str) -> PairsError:
    return PairsError(f"{path}: {message}")


@dataclasses.dataclass(frozen=True)
class Recording:
    """The rows of one (run, vehicle), SI units, in file order: ``lines`` are their 1-based file lines."""

    run: str
    vehicle: str
    lines: np.ndarray
    columns: dict[str, np.ndarray]  # time + the mapped quantities, NaN where a cell is empty


@dataclasses.dataclass(frozen=True)
class PairsFile:
    path: Path
    sha256: str
    rows: int
    period: float  # s, the median time step within recordings
    recordings: tuple[Recording, ...]
    settings: dict[str, str | None] = dataclasses.field(default_factory=dict)  # car -> its setting (column ``setting``)
    mixed: tuple[str, ...] = ()  # cars whose rows state several settings (their setting: None)
    run_settings: dict[tuple[str, str], str | None] = dataclasses.field(default_factory=dict)  # (run, car) -> its setting


def _header(path: Path, header: list[str], spec: RecordedSpec) -> dict[str, int]:
    """drivefed name -> column index; refuses a missing or repeated column."""
    header = [c.strip() for c in header]
    index: dict[str, int] = {}
    for name, column in spec.columns:
        hits = [j for j, h in enumerate(header) if h == column]
        if not hits:
            raise _fail(path, f"line 1: no column {column!r} (recorded.columns.{name}); the header has: "
                              f"{', '.join(repr(h) for h in header)}{_delimiter_hint(header)}")
        if len(hits) > 1:
            raise _fail(path, f"line 1: column {column!r} (recorded.columns.{name}) appears {len(hits)} times")
        index[name] = hits[0]
    return index


def _delimiter_hint(header: list[str]) -> str:
    """A note for a header that is one cell holding ';' or tabs: the file is not comma-separated."""
    if len(header) == 1:
        for mark, name in ((";", "';'"), ("\t", "tab")):
            if mark in header[0]:
                return f" (the file looks {name}-delimited; drivefed reads ',')"
    return ""


def _number(path: Path, line: int, column: str, cell: str) -> float:
    """The cell's number; a text that is not one (``NA``, ``nan``, ``fast``) or is infinite is refused:
    only an empty cell is a missing sample."""
    try:
        x = float(cell)
    except ValueError:
        x = math.nan
    if math.isnan(x):
        raise _fail(path, f"line {line}, column {column!r}: not a number: {cell!r} "
                          f"(leave the cell empty for a missing sample)")
    if math.isinf(x):
        raise _fail(path, f"line {line}, column {column!r}: not a finite number: {cell!r}")
    return x


def _csv_rows(path: Path, lines) -> Iterator[list[str]]:
    """The CSV rows of ``lines``; a malformed one (a cell above the csv module's field limit)
    raises :class:`PairsError` naming its line."""
    reader = csv.reader(lines)
    while True:
        try:
            yield next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            line = reader.line_num
            if "field larger than field limit" in str(exc):
                raise _fail(path, f"line {line}: a cell longer than {csv.field_size_limit()} characters "
                                  f"(not a file of numbers?)") from None
            raise _fail(path, f"line {line}: not a CSV row: {exc}") from None


def _blank(cells: list[str]) -> bool:
    return not any(c.strip() for c in cells)


def _check_values(path: Path, raw: dict[str, np.ndarray], cols: dict[str, np.ndarray], spec: RecordedSpec,
                  cleaning: Cleaning) -> None:
    """Refuse a mapped column with no value in any row, and impossible values
    (:func:`sim.recorded.cleaning.impossible_samples`, on ``cols`` in SI; ``raw``: as written) where
    ``cleaning.impossible`` is "refuse" or a column holds more than :data:`~sim.recorded.cleaning.MOSTLY_IMPOSSIBLE`
    of them (else the cleaning masks them)."""
    col_name = dict(spec.columns)
    for name, x in cols.items():
        known = int(np.isfinite(x).sum())
        if not known:
            raise _fail(path, f"column {col_name[name]!r} (recorded.columns.{name}) has no value in any row")
        if name == "time":
            continue
        bad = np.flatnonzero(impossible_samples(name, x))
        if not bad.size:
            continue
        k = int(bad[0])
        value = f"{raw[name][k]:g} {spec.unit(UNIT_OF[name])}"
        if cleaning.impossible == "refuse":
            raise _fail(path, f"line {k + 2}, column {col_name[name]!r}: {impossible_reason(name, x[k])} {value} "
                              f'([recorded.cleaning] impossible = "refuse")')
        if bad.size > MOSTLY_IMPOSSIBLE * known:
            raise _fail(path, f"column {col_name[name]!r}: {bad.size} of its {known} values are impossible "
                              f"({impossible_reason(name)}; the first {value} at line {k + 2}): not glitches to mask; "
                              f"check recorded.units and recorded.columns")


def read_pairs(path: str | Path, spec: RecordedSpec, cleaning: Cleaning = Cleaning()) -> PairsFile:
    """Parse one file into its recordings (SI units); raise :class:`PairsError` on any refusal
    (``cleaning.impossible``: whether an impossible value is refused, :func:`_check_values`).

    The file is read row by row (never held whole): a recording longer than
    ``MAX_SAMPLES_PER_RUN`` rows is refused at its first row over the limit."""
    path = Path(path)
    sha, lines = recorded_lines(path, PairsError)
    rows = _csv_rows(path, lines)
    header = next(rows, None)
    if header is None or _blank(header):
        if header is None or all(_blank(cells) for cells in rows):
            raise _fail(path, "empty file (no header row)")
    index = _header(path, header, spec)
    col_name = dict(spec.columns)
    width = len(header)
    numeric = [n for n in NUMERIC if n in index]
    values = {name: array("d") for name in numeric}
    recording_of_row = array("q")  # the recording (run, vehicle) of each row, numbered in order of appearance
    recordings_seen: dict[tuple[str, str], int] = {}
    counts: list[int] = []
    stated: dict[str, set[str]] = {}  # car -> the settings its rows state
    stated_runs: dict[tuple[str, str], set[str]] = {}  # (run, car) -> the settings its rows state
    named: set[str] = set()  # vehicle names checked
    blank: list[list[str]] = []  # blank rows not yet known to be trailing
    n_rows = 0  # data rows
    for row in rows:
        if _blank(row):
            blank.append(row)
            continue
        for cells in [*blank, row]:  # blank rows followed by data are rows (and refused below)
            line = n_rows + 2
            n_rows += 1
            if len(cells) != width:
                raise _fail(path, f"line {line}: {len(cells)} cells, the header has {width}")
            for name in numeric:
                cell = cells[index[name]].strip()
                if cell:
                    values[name].append(_number(path, line, col_name[name], cell))
                elif name == "time":
                    raise _fail(path, f"line {line}, column {col_name['time']!r}: missing time")
                else:
                    values[name].append(math.nan)
            vehicle = cells[index["vehicle"]].strip()
            if vehicle not in named:
                problem = name_problem(vehicle)
                if problem:
                    raise _fail(path, f"line {line}, column {col_name['vehicle']!r}: vehicle name {vehicle!r}: {problem}")
                named.add(vehicle)
            if "setting" in index:
                cell = cells[index["setting"]].strip()
                setting = setting_of(cell) if cell else None
                if cell and setting is None:
                    raise _fail(path, f"line {line}, column {col_name['setting']!r}: setting {cell!r} is not one of "
                                      f"{', '.join(SETTINGS)} (or S, M, L); leave the cell empty when it is not known")
                got = stated.setdefault(vehicle, set())
                if setting:
                    got.add(setting)
            run = ""
            if "run" in index:
                run = cells[index["run"]].strip()
                if not run:
                    raise _fail(path, f"line {line}, column {col_name['run']!r}: empty run")
                if "setting" in index:
                    got = stated_runs.setdefault((run, vehicle), set())
                    if setting:
                        got.add(setting)
            k = recordings_seen.setdefault((run, vehicle), len(recordings_seen))
            if k == len(counts):
                counts.append(0)
            counts[k] += 1
            if counts[k] > MAX_SAMPLES_PER_RUN:
                where = f"run {run!r}, " if "run" in index else ""
                raise _fail(path, f"line {line}, column {col_name['vehicle']!r}: {where}vehicle {vehicle!r} has more than "
                                  f"{MAX_SAMPLES_PER_RUN} rows, above the limit of {MAX_SAMPLES_PER_RUN} samples per run"
                                  + ("" if "run" in index else " (a run column, recorded.columns.run, splits a file into runs)"))
            recording_of_row.append(k)
        blank = []
    if not n_rows:
        raise _fail(path, "line 1: a header and no data rows")
    raw = {name: np.frombuffer(values[name], dtype=np.float64) for name in numeric}  # as written
    cols = {name: x * PAIRS_UNITS[UNIT_OF[name]][spec.unit(UNIT_OF[name])] for name, x in raw.items()}
    _check_values(path, raw, cols, spec, cleaning)
    codes = np.frombuffer(recording_of_row, dtype=np.int64)
    by_recording = np.split(np.argsort(codes, kind="stable"), np.cumsum(counts)[:-1])  # rows in file order
    recordings = []
    steps = []
    for (run, vehicle), idx in zip(recordings_seen, by_recording):
        t = cols["time"][idx]
        dt = np.diff(t)
        back = np.flatnonzero(dt <= 0)
        if back.size:
            k = int(back[0]) + 1
            where = f"run {run!r}, " if "run" in index else ""
            how = "repeats" if dt[k - 1] == 0 else "goes backwards"
            raise _fail(path, f"line {int(idx[k]) + 2}, column {col_name['time']!r}: time {how} within {where}vehicle "
                              f"{vehicle!r} ({t[k - 1]:g} s then {t[k]:g} s)")
        steps.append(dt)
        recordings.append(Recording(run=run, vehicle=vehicle, lines=idx + 2, columns={n: c[idx] for n, c in cols.items()}))
    all_steps = np.concatenate(steps)
    if not all_steps.size:
        raise _fail(path, "every recording has a single row: no time step to measure the sampling period from")
    settings = {car: agreed(got) for car, got in stated.items()}
    return PairsFile(path=path, sha256=sha, rows=n_rows, period=float(np.median(all_steps)),
                     recordings=tuple(recordings), settings=settings,
                     mixed=tuple(sorted(car for car, got in stated.items() if len(got) > 1)),
                     run_settings={key: agreed(got) for key, got in stated_runs.items()})


def _split(t: np.ndarray, limit: float) -> list[tuple[int, int]]:
    """(start, stop) row ranges between time steps above ``limit``."""
    cuts = np.flatnonzero(np.diff(t) > limit) + 1
    edges = [0, *cuts.tolist(), t.size]
    return list(zip(edges[:-1], edges[1:]))


def _on_grid(path: Path, rec: Recording, a: int, b: int, dt: float, column: str) -> tuple[dict[str, np.ndarray], int]:
    """A piece's rows placed on the grid t₀ + k·dt (steps within the split limit, so a row or two may be
    missing); (columns without time, grid rows not in the file)."""
    t = rec.columns["time"][a:b]
    grid = np.rint((t - t[0]) / dt).astype(np.int64)
    off = np.abs(t - t[0] - grid * dt) > 0.25 * dt
    twice = np.concatenate([[False], np.diff(grid) < 1])
    bad = np.flatnonzero(off | twice)
    if bad.size:
        k = int(bad[0])
        raise _fail(path, f"line {int(rec.lines[a + k])}, column {column!r}: {t[k]:g} s is off the {dt:g} s grid "
                          f"of its recording (started at {t[0]:g} s)")
    n = int(grid[-1]) + 1
    out = {}
    for name, x in rec.columns.items():
        if name != "time":
            full = np.full(n, np.nan)
            full[grid] = x[a:b]
            out[name] = full
    return out, n - (b - a)


def _resampled(rec: Recording, a: int, b: int, dt: float) -> dict[str, np.ndarray]:
    """A piece linearly interpolated onto t₀ + k·dt, k = 0 … ⌊(t_end − t₀)/dt⌋ (NaN next to a missing value)."""
    t = rec.columns["time"][a:b]
    n = int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1
    tg = t[0] + np.arange(n) * dt
    j = np.clip(np.searchsorted(t, tg, side="right") - 1, 0, max(t.size - 2, 0))
    out = {}
    for name, x in rec.columns.items():
        if name == "time":
            continue
        x = x[a:b]
        if t.size == 1:
            out[name] = x.copy()
            continue
        w = (tg - t[j]) / (t[j + 1] - t[j])
        exact = w == 0  # on a sample: its value, whatever its neighbour
        out[name] = np.where(exact, x[j], x[j] * (1 - w) + x[j + 1] * w)
        out[name] = np.where(w == 1, x[j + 1], out[name])
    return out


def _period_advice(period: float, step_length: float, spec: RecordedSpec) -> str:
    """What makes a file of sampling period ``period`` (s) import at ``step_length``: only what the config accepts."""
    if spec.unit("time") == "s" and period > MAX_STEP_LENGTH:  # no step_length can be that: milliseconds?
        return (f'step_length is at most {MAX_STEP_LENGTH:g} s: if the times are in milliseconds, set '
                f'recorded.units.time = "ms" (a step of {period / 1000:g} s)')
    if MIN_STEP_LENGTH <= period <= MAX_STEP_LENGTH and abs(period / MIN_STEP_LENGTH - round(period / MIN_STEP_LENGTH)) <= 1e-6:
        return (f"set step_length = {period:g}, or recorded.resample = true to interpolate linearly onto the "
                f"{step_length:g} s grid")
    return f"set recorded.resample = true to interpolate linearly onto the {step_length:g} s grid"


def _refuse_long_grids(f: PairsFile, limit: float, dt: float, column: str) -> None:
    """A recording resampled onto more than ``MAX_SAMPLES_PER_RUN`` grid points (a coarse file onto a fine
    step) is refused before it is built."""
    for rec in f.recordings:
        t = rec.columns["time"]
        samples = sum(int(np.floor((t[b - 1] - t[a]) / dt + 1e-9)) + 1 for a, b in _split(t, limit))
        if samples > MAX_SAMPLES_PER_RUN:
            where = f"run {rec.run!r}, " if rec.run else ""
            raise _fail(f.path, f"line {int(rec.lines[0])}, column {column!r}: {where}vehicle {rec.vehicle!r} resampled "
                                f"onto the {dt:g} s grid is {samples} samples, above the limit of {MAX_SAMPLES_PER_RUN} "
                                f"samples per run")


def import_pairs(path: Path, spec: RecordedSpec, step_length: float, cleaning: Cleaning = Cleaning()) -> RecordedFile:
    """The adapter of ``format = "pairs"`` (:data:`sim.recorded.importer.ADAPTERS`): one file read and cleaned."""
    f = read_pairs(path, spec, cleaning)
    time_column = spec.column("time")
    if abs(f.period - step_length) > 1e-6 + 1e-4 * step_length and not spec.resample:
        raise _fail(f.path, f"column {time_column!r}: sampling period {f.period:g} s (the median time step) differs "
                            f"from step_length {step_length:g} s; {_period_advice(f.period, step_length, spec)}")
    resample = spec.resample and abs(f.period - step_length) > 1e-6 + 1e-4 * step_length
    limit = SPLIT * (f.period if resample else step_length)  # s: a longer time step splits a recording
    split_at = limit
    if resample and limit > cleaning.max_fill:  # interpolation spans no more than the cleaning fills: split there
        if f.period > cleaning.max_fill * (1 + 1e-6):
            raise _fail(f.path, f"column {time_column!r}: sampling period {f.period:g} s is longer than "
                                f"recorded.cleaning.max_fill {cleaning.max_fill:g} s, the longest stretch the import "
                                f"interpolates: resampling would span every step; raise max_fill to at least {f.period:g}")
        limit, split_at = cleaning.max_fill, cleaning.max_fill * (1 + 1e-6)  # a step of max_fill (+ rounding) passes
    if resample:
        _refuse_long_grids(f, split_at, step_length, time_column)
    segments: list[Segment] = []
    reports = []
    missing = 0
    per_vehicle: dict[str, int] = {}
    duration = 0.0
    for rec in f.recordings:
        pieces = []
        for a, b in _split(rec.columns["time"], split_at):
            if resample:
                cols = _resampled(rec, a, b, step_length)
            else:
                cols, skipped = _on_grid(f.path, rec, a, b, step_length, time_column)
                missing += skipped
            pieces.append((float(rec.columns["time"][a]), cols))
            duration += next(iter(cols.values())).size * step_length
        segs, report = clean_recording(pieces, step_length, cleaning, follower=rec.vehicle, leader=LEADER,
                                       position=None, run=rec.run if spec.column("run") else None,
                                       time_gaps=len(pieces) - 1)
        for s in segs:  # one vehicle's segments are numbered across the runs of the file
            k = per_vehicle.get(rec.vehicle, 0)
            segments.append(dataclasses.replace(s, index=k))
            per_vehicle[rec.vehicle] = k + 1
        reports.append(report)
    first = {}
    for rec in f.recordings:
        first.setdefault(rec.vehicle, f"line {int(rec.lines[0])}, column {spec.column('vehicle')!r}")
    units = {q: spec.unit(q) for q in ("speed", "gap", "accel")}
    if spec.unit("time") != "s":  # time in seconds is not recorded: the manifests written before the key stay as they were
        units["time"] = spec.unit("time")
    details = {"columns": dict(spec.columns), "units": units,
               "runs": sorted({r.run for r in f.recordings}) if spec.column("run") else None,
               "vehicles": sorted(first), "sampling_period": round(f.period, 9),
               **({"settings": dict(sorted(f.settings.items())), "mixed_settings": list(f.mixed)}
                  if spec.column("setting") else {})}
    import_details = {"rows": f.rows, "recordings": len(f.recordings), "time_gap_above": round(limit, 9),
                      "resampled": ({"from_period": round(f.period, 9), "to_step": step_length,
                                     "method": "linear interpolation per piece onto t0 + k*step_length"}
                                    if resample else None)}
    return RecordedFile(path=f.path, sha256=f.sha256, stem=recorded_stem(f.path), cars=tuple(sorted(first)),
                        samples=f.rows, duration=duration, missing_rows=missing, segments=tuple(segments),
                        reports=tuple(reports), details=details, import_details=import_details, locations=first,
                        settings=dict(f.settings), run_settings=dict(f.run_settings) if spec.column("run") else {})


# ---------------------------------------------------------------- export: any experiment's datasets as pairs files

EXPORT_COLUMNS = ("time", "vehicle", "run", "speed", "leader_speed", "gap", "accel", "leader_accel")
EXPORT_CONFIG = "pairs.toml"
EXPORT_MARKER = ".drivefed-export.json"  # in an export's folder: the files export-pairs wrote there, by sha256
# the [model] table of the exported config: a recorded experiment's calibrated prior (its default) needs the
# dynamic preset, and its fitted actuator lag the follower's acceleration among the inputs
EXPORT_MODEL = ('preset = "dynamic"', 'inputs = ["gap", "dv", "speed", "leader_accel", "accel"]')


def _dataset_cells(path: Path, names: tuple[str, ...]) -> list[list[str]]:
    """The cells of ``names`` (in that order) of every row of one dataset file, as written."""
    from sim.base.text import read_utf8

    lines = read_utf8(path, PairsError, what="dataset file",
                      missing="dataset file missing (rerun python -m sim generate for this experiment)").splitlines()
    if not lines:
        raise _fail(path, "empty dataset file")
    header = lines[0].split(",")
    lack = [n for n in names if n not in header]
    if lack:
        raise _fail(path, f"line 1: dataset header has no column(s) {lack}: {header}")
    idx = [header.index(n) for n in names]
    out = []
    for i, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cells = line.split(",")
        if len(cells) != len(header):
            raise _fail(path, f"line {i}: {len(cells)} cells, the header has {len(header)}")
        out.append([cells[j] for j in idx])
    return out


def export_pairs(cfg, data_dir: Path, out_dir: Path) -> list[Path]:
    """Write the datasets of ``data_dir`` (an experiment's ``data/``) as pairs files in ``out_dir``, atomically.

    One ``<scenario>.csv.gz`` per scenario (a recorded file's stem, a simulated profile), with
    :data:`EXPORT_COLUMNS` in SI (and ``setting`` when the datasets know the cars' headway settings): the dataset
    cells as written (time from 0 in each run), ``run``
    = the dataset's key (``<scenario>`` or ``<scenario>~s<k>`` for a file's k-th segment), one
    run per (vehicle, dataset). Beside them ``pairs.toml``, a config importing them back
    (``[recorded] format = "pairs"``, the columns by their own names, recorded accelerations
    used, ``[recorded.cleaning]`` with the mask rules off and every run kept: the data were
    cleaned, or simulated; ``[model]`` :data:`EXPORT_MODEL`, so that it trains as written), and
    :data:`EXPORT_MARKER`, the sha256 of each. ``out_dir`` must be new, empty or an earlier export
    left as written (:func:`_check_replaceable`): export-pairs never removes a file it did not write.
    Stale data (manifest ``sim_hash`` not the config's) are refused. Returns the files written
    (``pairs.toml`` last).
    """
    import gzip

    from sim.base.atomic import replace_folder

    data_dir, out_dir = Path(data_dir), Path(out_dir)
    mpath = data_dir / "manifest.json"
    from sim.base.text import read_utf8

    text = read_utf8(mpath, PairsError, what="manifest",
                     missing=f"manifest missing: no datasets (run python -m sim generate {cfg.path} first)")
    try:
        manifest = json.loads(text)
        files = manifest["files"]
        if manifest.get("sim_hash") != cfg.sim_hash:
            raise _fail(mpath, f"sim_hash: the datasets are not {cfg.path}'s current ones "
                               f"(rerun python -m sim generate {cfg.path})")
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as exc:
        raise _fail(mpath, f"not a dataset manifest ({type(exc).__name__}: {exc})") from None
    by_scenario: dict[str, list[tuple[str, str, str, str]]] = {}  # scenario -> (file, vehicle, run, setting)
    roles: dict[str, set[str]] = {}
    for name, entry in sorted(files.items()):
        scenario, vehicle = entry["scenario"], entry["vehicle"]
        n, k = entry.get("segments", 1), entry.get("segment", 0)
        run = scenario if n == 1 else f"{scenario}~s{k}"
        by_scenario.setdefault(scenario, []).append((name, vehicle, run, entry.get("setting") or ""))
        role = entry.get("roles", entry.get("role"))
        roles.setdefault(scenario, set()).update([role] if isinstance(role, str) else role)
    wanted = ("time", "speed", "leader_speed", "gap", "accel", "leader_accel")
    # the headway setting travels as a column when the datasets know one (a recorded import's)
    columns = EXPORT_COLUMNS + (("setting",) if any(e[3] for es in by_scenario.values() for e in es) else ())
    blobs: dict[str, bytes] = {}
    for scenario, entries in by_scenario.items():
        rows = [",".join(columns)]
        for name, vehicle, run, setting in sorted(entries, key=lambda e: (e[1], e[2])):
            for t, v, vl, g, a, la in _dataset_cells(data_dir / name, wanted):
                rows.append(",".join((t, vehicle, run, v, vl, g, a, la, setting)[:len(columns)]))
        blobs[f"{scenario}.csv.gz"] = gzip.compress(("\n".join(rows) + "\n").encode(), mtime=0)
    train = [s for s in by_scenario if "train" in roles[s]]
    test = [s for s in by_scenario if "train" not in roles[s]]
    both = [s for s in train if "test" in roles[s]]
    quote = lambda names: ", ".join(f'"{n}.csv.gz"' for n in names)  # noqa: E731
    config = "\n".join([
        f"# {cfg.name}'s datasets as pairs files (python -m sim export-pairs); import them with",
        "# python -m sim generate on this file, then train with python -m federated train.",
        *([f"# trained on and tested in the source experiment, listed as training files here: {', '.join(both)}"]
          if both else []),
        f"seed = {cfg.seed}",
        f"step_length = {manifest['step_length']!r}",
        "",
        "[recorded]",
        'format = "pairs"',
        f"train = [{quote(train)}]",
        f"test = [{quote(test)}]",
        "",
        "[recorded.columns]",
        *[f'{c} = "{c}"' for c in columns],
        "",
        "# the datasets were cleaned when imported (or are simulated): no glitch masking, every run kept",
        "[recorded.cleaning]",
        "rate_tolerance = inf",
        "drift_tolerance = inf",
        "min_length = 0.0",
        "",
        "# what the calibrated prior of a recorded experiment needs; [federated] and [replay] tables may follow",
        "[model]",
        *EXPORT_MODEL,
        "",
    ])
    blobs[EXPORT_CONFIG] = config.encode()
    marker = json.dumps({"written_by": "python -m sim export-pairs",
                         "files": {name: hashlib.sha256(blob).hexdigest() for name, blob in sorted(blobs.items())}},
                        indent=1) + "\n"

    def fill(staging: Path) -> None:
        for name, blob in blobs.items():
            (staging / name).write_bytes(blob)
        (staging / EXPORT_MARKER).write_text(marker)

    _check_replaceable(out_dir)
    replace_folder(out_dir, fill)
    return [out_dir / n for n in blobs]


def _check_replaceable(out_dir: Path) -> None:
    """``out_dir`` is replaced whole: refuse a folder that is not empty unless it is an earlier export
    (:data:`EXPORT_MARKER`) holding only the files that export wrote, as it wrote them."""
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise PairsError(f"{out_dir}: --out: not a folder")
    held = sorted(p.name for p in out_dir.iterdir() if p.name != EXPORT_MARKER)
    refuse = (f"export-pairs replaces its folder whole, so it writes only a new or empty folder or one it wrote "
              f"before: give another --out")
    try:
        written = json.loads((out_dir / EXPORT_MARKER).read_text())["files"]
        if not isinstance(written, dict):
            raise TypeError("files is not a table")
    except FileNotFoundError:
        if held:
            raise PairsError(f"{out_dir}: --out: the folder holds other files ({_names(held)}) and no {EXPORT_MARKER}, "
                             f"so export-pairs did not write it; {refuse}") from None
        return
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise PairsError(f"{out_dir / EXPORT_MARKER}: not an export's record ({type(exc).__name__}: {exc}); "
                         f"{refuse}") from None
    others = [n for n in held if n not in written or not (out_dir / n).is_file()]
    if others:
        raise PairsError(f"{out_dir}: --out: the folder holds other files ({_names(others)}) than the export written "
                         f"there; {refuse}")
    for name in held:
        try:
            data = (out_dir / name).read_bytes()
        except OSError as exc:
            raise PairsError(f"{out_dir / name}: --out: cannot read: {exc.strerror or exc}") from None
        if hashlib.sha256(data).hexdigest() != written[name]:
            raise PairsError(f"{out_dir / name}: --out: changed since export-pairs wrote it (it would be lost); {refuse}")


def _names(names: list[str]) -> str:
    return ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")

