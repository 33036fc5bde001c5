"""Importer for the JRC OpenACC car-following format, as published (``.csv`` or ``.csv.gz``).

A file is five metadata rows (``Date``, ``Vehicle_order``, ``Number_of_vehicles``, ``ACC``,
``Distance_setting``), a header ``Time, Speed<i>, E<i>, N<i>, Lon<i>, Lat<i>, Alt<i>, …,
IVS<i>`` and one row per 0.1 s. Vehicle i+1 follows vehicle i; ``IVS<i>`` is their
bumper-to-bumper spacing (m). Vehicles are read by the indices the columns name, so a
file covering only some vehicles gives only the pairs whose two speeds and spacing all
exist (``short_setting_dynamic_part26``: 1→2, 5→6, 6→7).

:func:`read_openacc` parses and refuses (:class:`OpenACCError`, naming the file and the
mismatch) a file whose vehicle names cannot be assigned with certainty, a missing
metadata row, a non-monotonic time, a negative spacing. :func:`pair_segments` cleans one
file into follower segments by the rules every recorded format shares
(:func:`sim.recorded.cleaning.clean_recording`: glitches masked, short holes interpolated, long
ones split, short fragments dropped, every count in a :class:`~sim.recorded.cleaning.PairReport`).
:func:`sim.recorded.cleaning.segment_columns` turns a segment into the dataset columns of ``sim.datasets.recorder.COLUMNS``. The GNSS E/N are not used (they freeze for
seconds in some files). :func:`import_openacc` is the format's adapter for :mod:`sim.recorded.importer`;
it gives every car its headway setting (:func:`sim.recorded.settings.openacc_settings`: a "mixed" file's
cars unknown).
"""
from __future__ import annotations

import re
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.recorded.cleaning import Cleaning, PairReport, RecordedFile, Segment, clean_recording
from sim.config.specs import MAX_SAMPLES_PER_RUN, ConfigError
from sim.recorded.spec import recorded_stem
from sim.recorded.settings import openacc_settings
from sim.base.text import recorded_lines

METADATA_ROWS = ("Date", "Vehicle_order", "Number_of_vehicles", "ACC", "Distance_setting")
VEHICLE_FIELDS = ("Speed", "E", "N", "Lon", "Lat", "Alt")  # one group per vehicle index
_COLUMN = re.compile(r"^(Speed|E|N|Lon|Lat|Alt|IVS)(\d+)$")
FILE_STEP = 0.1  # s, the published sampling period (10 Hz)


class OpenACCError(ConfigError):
    """A recorded file cannot be imported with certainty; the message names the file and the mismatch."""


@dataclass(frozen=True)
class OpenACCFile:
    """One parsed file. ``time`` s on a regular grid (missing rows are NaN cells);
    ``speed[i]`` m/s and ``spacing[i]`` m (between vehicle i and i+1) by the column indices."""

    path: Path
    sha256: str
    date: str
    vehicle_order: tuple[str, ...]  # position 1 (the leader) first
    acc: str
    distance_setting: str
    time: np.ndarray
    speed: dict[int, np.ndarray]
    spacing: dict[int, np.ndarray]
    missing_rows: int  # grid rows absent from the file (time steps skipped)

    @property
    def stem(self) -> str:
        """The scenario key: the file name without ``.csv``/``.csv.gz``."""
        return recorded_stem(self.path)

    def pairs(self) -> list[tuple[int, str, str]]:
        """(leader index i, leader car, follower car) for every i with Speed<i>, Speed<i+1> and IVS<i>."""
        return [(i, self.vehicle_order[i - 1], self.vehicle_order[i]) for i in sorted(self.spacing)
                if i in self.speed and i + 1 in self.speed]


def _fail(path: Path, message: str) -> OpenACCError:
    return OpenACCError(f"{path}: {message}")


def _metadata(path: Path, lines: list[str]) -> dict[str, list[str]]:
    if len(lines) < len(METADATA_ROWS) + 1:
        raise _fail(path, f"{len(lines)} line(s): needs the {len(METADATA_ROWS)} metadata rows and a header")
    meta: dict[str, list[str]] = {}
    for row, name in enumerate(METADATA_ROWS):
        cells = [c.strip() for c in lines[row].split(",")]
        if cells[0] != name:
            got = cells[0] if cells[0] else "an empty cell"
            raise _fail(path, f"line {row + 1}: missing metadata row {name!r} (got {got!r}; "
                              f"expected rows {', '.join(METADATA_ROWS)} in this order)")
        values = cells[1:]
        while values and not values[-1]:
            values.pop()  # the published Vehicle_order rows end with a comma
        meta[name] = values
    return meta


def _vehicle_order(path: Path, meta: dict[str, list[str]]) -> tuple[str, ...]:
    names = meta["Vehicle_order"]
    if not names or any(not n for n in names):
        raise _fail(path, f"line 2: Vehicle_order has an empty name: {names}")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise _fail(path, f"line 2: Vehicle_order names {dup} more than once, so the columns cannot be assigned to cars")
    number = meta["Number_of_vehicles"]
    if len(number) != 1 or not number[0].isdigit():
        raise _fail(path, f"line 3: Number_of_vehicles must be one integer, got {number}")
    if int(number[0]) != len(names):
        raise _fail(path, f"Vehicle_order names {len(names)} vehicles but Number_of_vehicles is {number[0]}: "
                          f"the columns cannot be assigned to cars with certainty")
    return tuple(names)


def _columns(path: Path, header: list[str], n: int) -> dict[tuple[str, int], int]:
    line = len(METADATA_ROWS) + 1
    if not header or header[0] != "Time":
        raise _fail(path, f"line {line}: header must start with 'Time', got {header[:1]}")
    cols: dict[tuple[str, int], int] = {}
    for j, name in enumerate(header[1:], start=1):
        m = _COLUMN.match(name)
        if not m:
            raise _fail(path, f"line {line}: unknown column {name!r} (expected Speed/E/N/Lon/Lat/Alt/IVS<i>)")
        key = (m.group(1), int(m.group(2)))
        if key in cols:
            raise _fail(path, f"line {line}: column {name!r} appears twice")
        cols[key] = j
    for (kind, i) in cols:
        top = n - 1 if kind == "IVS" else n
        if not 1 <= i <= top:
            what = f"IVS{i} would be the spacing to vehicle {i + 1}" if kind == "IVS" else f"column {kind}{i}"
            raise _fail(path, f"{what}, but Vehicle_order / Number_of_vehicles list {n} vehicles: "
                              f"the columns cannot be assigned to cars with certainty")
    indices = sorted({i for (kind, i) in cols if kind != "IVS"})
    for i in indices:
        have = [f for f in VEHICLE_FIELDS if (f, i) in cols]
        if len(have) != len(VEHICLE_FIELDS):
            lack = [f"{f}{i}" for f in VEHICLE_FIELDS if (f, i) not in cols]
            raise _fail(path, f"line {line}: vehicle {i} has columns {[f'{f}{i}' for f in have]} but not {lack}: "
                              f"the columns cannot be assigned to cars with certainty")
    return cols


def read_openacc(path: str | Path, step_length: float = FILE_STEP) -> OpenACCFile:
    """Parse one file; raise :class:`OpenACCError` naming the file and the row/column on any refusal.

    ``step_length`` (s) must equal the recording's step (0.1 s); rows are placed on that
    grid by their ``Time`` (a skipped time step becomes a row of missing cells).
    """
    path = Path(path)
    sha, stream = recorded_lines(path, OpenACCError)
    lines = [line.rstrip("\r\n") for _, line in zip(range(len(METADATA_ROWS) + 1), stream)]
    meta = _metadata(path, lines)
    names = _vehicle_order(path, meta)
    header = [c.strip() for c in lines[len(METADATA_ROWS)].split(",")]
    cols = _columns(path, header, len(names))
    wanted = [("Time", 0)] + [(k, j) for k, j in sorted(cols.items(), key=lambda kv: kv[1]) if k[0] in ("Speed", "IVS")]
    idx = [j for _, j in wanted]
    cells_read = array("d")  # the wanted cells of every row, row after row (NaN: empty)
    width = len(header)
    first = len(METADATA_ROWS) + 2  # 1-based line of the first data row
    blank = 0  # blank lines not yet known to be trailing
    n_rows = 0
    for ln in stream:
        if not ln.strip():
            blank += 1
            continue
        if blank:  # a blank line between data rows is a row of no cells
            raise _fail(path, f"line {first + n_rows}: 1 cells, the header has {width}")
        line = first + n_rows
        n_rows += 1
        if n_rows > MAX_SAMPLES_PER_RUN:
            raise _fail(path, f"line {line}: more than {MAX_SAMPLES_PER_RUN} data rows, above the limit of "
                              f"{MAX_SAMPLES_PER_RUN} samples per run")
        cells = ln.rstrip("\r\n").split(",")
        if len(cells) != width:
            raise _fail(path, f"line {line}: {len(cells)} cells, the header has {width}")
        for j in idx:
            cell = cells[j].strip()
            if cell:
                try:
                    cells_read.append(float(cell))
                except ValueError:
                    raise _fail(path, f"line {line}, column {header[j]!r}: not a number: {cell!r}") from None
            else:
                cells_read.append(np.nan)
    if n_rows < 2:
        raise _fail(path, f"{n_rows} data row(s); needs at least 2")
    values = np.frombuffer(cells_read, dtype=np.float64).reshape(n_rows, len(idx))
    time = values[:, 0]
    if not np.isfinite(time).all():
        r = int(np.flatnonzero(~np.isfinite(time))[0])
        raise _fail(path, f"line {first + r}, column 'Time': missing time")
    steps = np.diff(time)
    if (steps <= 0).any():
        r = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise _fail(path, f"line {first + r}, column 'Time': time is not increasing ({time[r - 1]:g} s then {time[r]:g} s)")
    if abs(float(np.median(steps)) - step_length) > 1e-6:
        raise _fail(path, f"recorded step {float(np.median(steps)):g} s differs from step_length {step_length:g} s")
    grid = np.rint((time - time[0]) / step_length).astype(np.int64)
    off = np.abs(time - time[0] - grid * step_length) > 0.25 * step_length
    if off.any():
        r = int(np.flatnonzero(off)[0])
        raise _fail(path, f"line {first + r}, column 'Time': {time[r]:g} s is off the {step_length:g} s grid")
    rows = int(grid[-1]) + 1
    if rows > MAX_SAMPLES_PER_RUN:
        r = int(np.searchsorted(grid, MAX_SAMPLES_PER_RUN))
        raise _fail(path, f"line {first + r}, column 'Time': {time[r]:g} s is {grid[r]} steps of {step_length:g} s after "
                          f"the first row, above the limit of {MAX_SAMPLES_PER_RUN} samples per run")
    full = np.full((rows, len(idx)), np.nan)
    full[grid] = values
    speed: dict[int, np.ndarray] = {}
    spacing: dict[int, np.ndarray] = {}
    for c, ((kind, i), j) in enumerate(wanted[1:], start=1):
        col = full[:, c].copy()
        bad = np.flatnonzero(col < 0)
        if bad.size:
            r = int(np.searchsorted(grid, bad[0]))
            what = "negative spacing" if kind == "IVS" else "negative speed"
            raise _fail(path, f"line {first + r}, column {header[j]!r}: {what} {col[bad[0]]:g}")
        (spacing if kind == "IVS" else speed)[i] = col
    return OpenACCFile(path=path, sha256=sha, date="-".join(meta["Date"]), vehicle_order=names,
                       acc=",".join(meta["ACC"]), distance_setting=",".join(meta["Distance_setting"]),
                       time=time[0] + np.arange(rows) * step_length, speed=speed, spacing=spacing,
                       missing_rows=rows - n_rows)


def pair_segments(f: OpenACCFile, cleaning: Cleaning = Cleaning(),
                  step_length: float = FILE_STEP) -> tuple[list[Segment], list[PairReport]]:
    """Clean every pair of ``f`` into segments (:func:`sim.recorded.cleaning.clean_recording`); one report per pair."""
    segments: list[Segment] = []
    reports: list[PairReport] = []
    for i, leader, follower in f.pairs():
        cols = {"leader_speed": f.speed[i], "speed": f.speed[i + 1], "gap": f.spacing[i]}
        segs, report = clean_recording([(float(f.time[0]), cols)], step_length, cleaning,
                                       follower=follower, leader=leader, position=i + 1)
        segments += segs
        reports.append(report)
    return segments, reports


def import_openacc(path: Path, spec, step_length: float, cleaning: Cleaning = Cleaning()) -> RecordedFile:
    """The adapter of ``format = "openacc"`` (:data:`sim.recorded.importer.ADAPTERS`): one file read and cleaned."""
    f = read_openacc(path, step_length)
    segs, reports = pair_segments(f, cleaning, step_length)
    details = {"date": f.date, "vehicle_order": list(f.vehicle_order), "acc": f.acc,
               "distance_setting": f.distance_setting}
    settings = openacc_settings(f.stem, f.distance_setting.split(","), f.vehicle_order)
    return RecordedFile(path=f.path, sha256=f.sha256, stem=f.stem, cars=f.vehicle_order, samples=int(f.time.size),
                        duration=f.time.size * step_length, missing_rows=f.missing_rows, segments=tuple(segs),
                        reports=tuple(reports), details=details, settings=settings)
