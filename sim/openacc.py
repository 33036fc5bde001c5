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
file into follower segments (:class:`Cleaning`):

1. a spacing sample is *masked* (made missing) when the speeds contradict it: on either
   step beside it |d(IVS)/dt − (v_i − v_{i+1})| > ``rate_tolerance`` (m/s; sawtooth
   ramps and jumps), or it sits more than ``drift_tolerance`` m off the running median
   (``drift_window`` s) of IVS − ∫(v_i − v_{i+1}) dt (slow drift passes, glitches do not);
2. interior runs of missing cells ≤ ``max_fill`` s are linearly interpolated; longer runs
   (and runs at the ends) split the pair into segments;
3. segments shorter than ``min_length`` s are dropped.

Every count goes into :class:`PairReport`. :func:`segment_columns` turns a segment into the
dataset columns of ``sim.recorder.COLUMNS``.
"""
from __future__ import annotations

import gzip
import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.config import ConfigError, recorded_stem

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


@dataclass(frozen=True)
class Cleaning:
    """Defect handling of :func:`pair_segments` (see the module docstring)."""

    max_fill: float = 1.0         # s, longest interior run of missing cells interpolated
    min_length: float = 30.0      # s, shortest segment kept
    rate_tolerance: float = 3.0   # m/s, |d(IVS)/dt − Δv| above this masks both samples of the step
    drift_tolerance: float = 2.0  # m, |e − median(e)| above this masks, e = IVS − ∫Δv dt
    drift_window: float = 10.0    # s, window of that running median

    def as_dict(self) -> dict[str, float]:
        return {"max_fill": self.max_fill, "min_length": self.min_length, "rate_tolerance": self.rate_tolerance,
                "drift_tolerance": self.drift_tolerance, "drift_window": self.drift_window}


@dataclass(frozen=True)
class Segment:
    """A clean stretch of one pair: arrays of shape (rows,), row k at ``start + k·dt`` (file time, s)."""

    follower: str
    leader: str
    position: int  # the follower's position in Vehicle_order (2 = first follower)
    index: int     # segment number within the pair, 0-based in time order
    start: float
    leader_speed: np.ndarray
    speed: np.ndarray
    gap: np.ndarray

    @property
    def rows(self) -> int:
        return int(self.speed.size)


@dataclass(frozen=True)
class PairReport:
    """What cleaning did to one pair (counts of grid cells/samples, seconds)."""

    follower: str
    leader: str
    position: int
    rows: int
    cells_interpolated: dict[str, int]  # column kind (leader_speed, speed, gap) -> cells filled
    masked: dict[str, int] = field(default_factory=dict)  # rule (rate, drift) -> spacing samples masked
    segments: int = 0
    dropped_fragments: int = 0
    dropped_seconds: float = 0.0
    kept_seconds: float = 0.0

    def as_dict(self) -> dict:
        return {"follower": self.follower, "leader": self.leader, "position": self.position, "rows": self.rows,
                "cells_interpolated": dict(self.cells_interpolated), "masked": dict(self.masked),
                "segments": self.segments, "dropped_fragments": self.dropped_fragments,
                "dropped_seconds": round(self.dropped_seconds, 3), "kept_seconds": round(self.kept_seconds, 3)}


def _fail(path: Path, message: str) -> OpenACCError:
    return OpenACCError(f"{path}: {message}")


def _read_text(path: Path) -> tuple[str, str]:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise _fail(path, f"cannot read: {exc.strerror or exc}") from None
    sha = hashlib.sha256(data).hexdigest()
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as exc:
            raise _fail(path, f"corrupt gzip: {exc}") from None
    try:
        return data.decode("utf-8-sig"), sha
    except UnicodeDecodeError as exc:
        raise _fail(path, f"not UTF-8 text: {exc}") from None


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
    text, sha = _read_text(path)
    lines = text.splitlines()
    meta = _metadata(path, lines)
    names = _vehicle_order(path, meta)
    header = [c.strip() for c in lines[len(METADATA_ROWS)].split(",")]
    cols = _columns(path, header, len(names))
    wanted = [("Time", 0)] + [(k, j) for k, j in sorted(cols.items(), key=lambda kv: kv[1]) if k[0] in ("Speed", "IVS")]
    idx = [j for _, j in wanted]
    body = [ln for ln in lines[len(METADATA_ROWS) + 1:]]
    while body and not body[-1].strip():
        body.pop()
    if len(body) < 2:
        raise _fail(path, f"{len(body)} data row(s); needs at least 2")
    values = np.full((len(body), len(idx)), np.nan)
    width = len(header)
    first = len(METADATA_ROWS) + 2  # 1-based line of the first data row
    for r, ln in enumerate(body):
        cells = ln.split(",")
        if len(cells) != width:
            raise _fail(path, f"line {first + r}: {len(cells)} cells, the header has {width}")
        for c, j in enumerate(idx):
            cell = cells[j].strip()
            if cell:
                try:
                    values[r, c] = float(cell)
                except ValueError:
                    raise _fail(path, f"line {first + r}, column {header[j]!r}: not a number: {cell!r}") from None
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
                       missing_rows=rows - len(body))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of every run of True in ``mask``."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def _fill_short(x: np.ndarray, max_cells: int) -> tuple[np.ndarray, int]:
    """Linearly interpolate interior NaN runs of at most ``max_cells``; returns (filled copy, cells filled)."""
    out = x.copy()
    filled = 0
    for a, b in _runs(np.isnan(x)):
        if a == 0 or b == x.size or b - a > max_cells:
            continue
        out[a:b] = np.interp(np.arange(a, b), [a - 1, b], [x[a - 1], x[b]])
        filled += b - a
    return out, filled


def _running_median(x: np.ndarray, half: int) -> np.ndarray:
    """Centred running median over 2·half+1 samples, ignoring NaN (NaN where the window has none)."""
    padded = np.concatenate([np.full(half, np.nan), x, np.full(half, np.nan)])
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
    out = np.full(x.size, np.nan)
    ok = np.isfinite(windows).any(axis=1)
    out[ok] = np.nanmedian(windows[ok], axis=1)
    return out


def glitch_mask(gap: np.ndarray, leader_speed: np.ndarray, speed: np.ndarray, dt: float,
                cleaning: Cleaning = Cleaning()) -> tuple[np.ndarray, dict[str, int]]:
    """Spacing samples the speeds contradict (bool array) and how many each rule masked.

    ``rate``: both samples of a step with |(g[k+1] − g[k])/dt − (Δv[k] + Δv[k+1])/2| >
    ``rate_tolerance``; ``drift``: |e − running median(e)| > ``drift_tolerance`` with
    e = g − ∫Δv dt (trapezoid), among the samples the rate rule left.
    """
    dv = leader_speed - speed
    residual = np.diff(gap) / dt - (dv[:-1] + dv[1:]) / 2
    bad_step = np.abs(np.nan_to_num(residual, nan=0.0)) > cleaning.rate_tolerance
    rate = np.zeros(gap.size, bool)
    rate[:-1] |= bad_step
    rate[1:] |= bad_step
    rate &= np.isfinite(gap)
    known = np.isfinite(dv)
    dv_filled = np.interp(np.arange(dv.size), np.flatnonzero(known), dv[known]) if known.any() else np.zeros_like(dv)
    integral = np.concatenate([[0.0], np.cumsum((dv_filled[:-1] + dv_filled[1:]) / 2 * dt)])
    e = np.where(rate, np.nan, gap - integral)
    med = _running_median(e, max(1, int(round(cleaning.drift_window / dt / 2))))
    drift = np.isfinite(e) & (np.abs(e - med) > cleaning.drift_tolerance)
    return rate | drift, {"rate": int(rate.sum()), "drift": int(drift.sum())}


def pair_segments(f: OpenACCFile, cleaning: Cleaning = Cleaning(),
                  step_length: float = FILE_STEP) -> tuple[list[Segment], list[PairReport]]:
    """Clean every pair of ``f`` into segments (module docstring); one report per pair."""
    max_cells = int(round(cleaning.max_fill / step_length))
    min_rows = int(round(cleaning.min_length / step_length))
    segments: list[Segment] = []
    reports: list[PairReport] = []
    for i, leader, follower in f.pairs():
        vl_raw, v_raw, g_raw = f.speed[i], f.speed[i + 1], f.spacing[i]
        mask, masked = glitch_mask(g_raw, vl_raw, v_raw, step_length, cleaning)
        g_raw = np.where(mask, np.nan, g_raw)
        vl, n_vl = _fill_short(vl_raw, max_cells)
        v, n_v = _fill_short(v_raw, max_cells)
        g, n_g = _fill_short(g_raw, max_cells)
        ok = np.isfinite(vl) & np.isfinite(v) & np.isfinite(g)
        kept = dropped = 0
        dropped_rows = kept_rows = 0
        for a, b in _runs(ok):
            if b - a < min_rows:
                dropped += 1
                dropped_rows += b - a
                continue
            segments.append(Segment(follower=follower, leader=leader, position=i + 1, index=kept,
                                    start=float(f.time[a]), leader_speed=vl[a:b], speed=v[a:b], gap=g[a:b]))
            kept += 1
            kept_rows += b - a
        # cells filled inside kept segments only would be the stricter count; these are all fills of the pair
        reports.append(PairReport(follower=follower, leader=leader, position=i + 1, rows=int(f.time.size),
                                  cells_interpolated={"leader_speed": n_vl, "speed": n_v, "gap": n_g},
                                  masked=masked, segments=kept, dropped_fragments=dropped,
                                  dropped_seconds=dropped_rows * step_length, kept_seconds=kept_rows * step_length))
    return segments, reports


def segment_columns(seg: Segment, dt: float) -> dict[str, np.ndarray]:
    """The dataset columns (``sim.recorder.COLUMNS``) of one segment, time from 0.

    leader_accel[k] = (vL[k+1] − vL[k])/dt, the leader's uniform acceleration over
    [t_k, t_k+1] (last row repeats), as the engine logs it. accel[k] = (v[k] − v[k−1])/dt,
    the follower's acceleration over the step that ended at t_k (what the engine logs for
    a controller without its own ``accel``; known at t_k, so it never leaks the next-step
    target); row 0 repeats row 1. Positions integrate the recorded speeds (trapezoid, the
    engine's ballistic update): pos[0] = 0, leader_pos[0] = gap[0] (the leader's rear
    bumper, length unknown), so leader_pos − pos is the integrated-speed gap and its
    difference to ``gap`` the recording's drift. The GNSS E/N are not used (they freeze
    for seconds in some files).
    """
    vl, v, g = seg.leader_speed, seg.speed, seg.gap
    la = np.diff(vl) / dt
    leader_accel = np.append(la, la[-1])
    fa = np.diff(v) / dt
    accel = np.concatenate([[fa[0]], fa])
    pos = np.concatenate([[0.0], np.cumsum((v[:-1] + v[1:]) / 2 * dt)])
    leader_pos = g[0] + np.concatenate([[0.0], np.cumsum((vl[:-1] + vl[1:]) / 2 * dt)])
    return {"time": np.arange(v.size) * dt, "leader_speed": vl, "leader_accel": leader_accel, "speed": v,
            "accel": accel, "gap": g, "leader_pos": leader_pos, "pos": pos}
