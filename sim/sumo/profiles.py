"""Leader speed profiles on the step grid.

``leader_speeds(spec, step_length)`` returns the leader speed (m/s) at t_k = k·dt,
k = 0 … N−1 with N = round(duration/dt) samples (19.7 s at 0.1 s → 197 rows). Between
samples the leader accelerates uniformly, so its acceleration over step k is
(v[k+1] − v[k])/dt. Ramps are built from the exact piecewise-linear speed v(t), so a ramp
starting or ending off the grid is sampled, not rounded.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from sim.config.specs import MAX_SAMPLES_PER_RUN, ProfileSpec
from sim.sumo.network import LANE_SPEED
from sim.base.text import read_utf8


class ProfileError(ValueError):
    """A recorded profile file is malformed; the message names the file and the row."""


def sample_count(duration: float, step_length: float) -> int:
    """N = round(duration/dt) samples (at least 2)."""
    n = int(round(duration / step_length))
    if n < 2:
        raise ProfileError(f"duration {duration} s gives {n} sample(s) at step {step_length} s; need >= 2")
    return n


def _piecewise_linear(knots_t: list[float], knots_v: list[float], n: int, dt: float) -> np.ndarray:
    t = np.arange(n) * dt
    return np.interp(t, knots_t, knots_v)


def leader_speeds(spec: ProfileSpec, step_length: float) -> np.ndarray:
    """Leader speed (m/s) at t_k = k·step_length for the profile ``spec``."""
    if spec.kind == "repeat":  # a fleet's derived profile (sim.datasets.fleet.RepeatProfile)
        return repeat_speeds(spec, step_length)
    p = dict(spec.params)
    if spec.kind == "csv":
        return _csv_speeds(Path(p["path"]), p["time_column"], p["speed_column"], p["duration"], step_length,
                           key=f"profiles.{spec.name}")
    duration = p["duration"]
    n = sample_count(duration, step_length)
    end = (n - 1) * step_length + 1.0  # np.interp holds the last knot beyond it
    if spec.kind == "cruise":
        knots = [(0.0, p["speed"]), (end, p["speed"])]
    elif spec.kind in ("decel", "accel"):
        v0, v1, t0 = p["speed_start"], p["speed_end"], p["start"]
        t1 = t0 + abs(v1 - v0) / p["rate"]
        knots = [(0.0, v0), (t0, v0), (t1, v1), (max(end, t1), v1)]
    elif spec.kind == "oscillation":
        hi, lo = p["speed_high"], p["speed_low"]
        t1 = p["cruise_before"]
        t2 = t1 + (hi - lo) / p["decel_rate"]
        t3 = t2 + p["hold_low"]
        t4 = t3 + (hi - lo) / p["accel_rate"]
        knots = [(0.0, hi), (t1, hi), (t2, lo), (t3, lo), (t4, hi), (max(end, t4), hi)]
    else:  # load_config only admits the kinds above
        raise ProfileError(f"{spec.source}: profiles.{spec.name}.kind: unknown kind {spec.kind!r}")
    kt, kv = zip(*knots)
    return _piecewise_linear(list(kt), list(kv), n, step_length)


def _read_text(path: Path) -> str:
    """A CSV file's text: UTF-8, a leading BOM (Excel writes one) dropped; errors name file and row."""
    return read_utf8(path, ProfileError, what="CSV file", unit="row")


def _csv_speeds(path: Path, time_column: str, speed_column: str, duration: float | None,
                step_length: float, key: str = "profile") -> np.ndarray:
    """Read a recorded (time s, speed m/s) profile and resample it linearly to the step grid.

    Time is shifted to start at 0. Rows must have strictly increasing finite time and a
    finite speed in [0, the road's limit]; the first offending row is named (row 1 is the
    header). The resampled run may have at most ``MAX_SAMPLES_PER_RUN`` samples.
    """
    text = _read_text(path)
    with io.StringIO(text, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise ProfileError(f"{path}: empty file (expected a header with {time_column!r} and {speed_column!r})")
        header = [h.strip() for h in header]
        for col in (time_column, speed_column):
            if col not in header:
                raise ProfileError(f"{path}: row 1: no column {col!r} in header {header}")
        it, iv = header.index(time_column), header.index(speed_column)
        times: list[float] = []
        speeds: list[float] = []
        for row_number, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            try:
                t = float(row[it])
                v = float(row[iv])
            except (ValueError, IndexError):
                raise ProfileError(f"{path}: row {row_number}: not a number in {row!r}") from None
            if not math.isfinite(t) or not math.isfinite(v):
                raise ProfileError(f"{path}: row {row_number}: NaN or infinite value (time={row[it]}, speed={row[iv]})")
            if v < 0:
                raise ProfileError(f"{path}: row {row_number}: negative speed {v} m/s")
            if v > LANE_SPEED:
                raise ProfileError(f"{path}: row {row_number}: speed {v} m/s is above the road's speed limit "
                                   f"of {LANE_SPEED} m/s")
            if times and t <= times[-1]:
                raise ProfileError(f"{path}: row {row_number}: time {t} s is not after the previous row's {times[-1]} s")
            times.append(t)
            speeds.append(v)
    if len(times) < 2:
        raise ProfileError(f"{path}: needs at least 2 data rows, has {len(times)}")
    t = np.asarray(times) - times[0]
    span = float(t[-1])
    if duration is None:
        if span / step_length >= MAX_SAMPLES_PER_RUN:
            raise ProfileError(f"{path}: the recording spans {span:g} s, {span / step_length:.3g} samples at step "
                               f"{step_length} s, above the limit of {MAX_SAMPLES_PER_RUN} samples per run "
                               f"(set {key}.duration to use part of it)")
        n = int(math.floor(span / step_length + 1e-9)) + 1  # every grid time inside the recording
    else:
        n = sample_count(duration, step_length)
        if (n - 1) * step_length > span + 1e-9:
            raise ProfileError(f"{path}: duration {duration} s needs samples up to {(n - 1) * step_length:g} s, "
                               f"but the recording spans {span:g} s")
    if n < 2:
        raise ProfileError(f"{path}: the recording spans {span:g} s, shorter than two steps of {step_length} s")
    return np.interp(np.arange(n) * step_length, t, np.asarray(speeds))


def leader_accels(speeds: np.ndarray, step_length: float) -> np.ndarray:
    """Acceleration (m/s²) over step k, a[k] = (v[k+1] − v[k])/dt; the last sample repeats a[N−2]."""
    a = np.diff(speeds) / step_length
    return np.append(a, a[-1] if a.size else 0.0)


def distance(speeds: np.ndarray, step_length: float) -> float:
    """Distance (m) the leader covers over the profile (trapezoid, exact for uniform acceleration)."""
    return float(np.sum(speeds[:-1] + speeds[1:]) * step_length / 2)


def repeat_speeds(spec, step_length: float) -> np.ndarray:
    """Leader speeds (m/s) of a derived profile (``spec.base_spec`` played forward, backward, forward, ...
    for ``spec``'s duration): base samples at i mod 2(N−1), mirrored past N−1, so the speed stays continuous."""
    base = leader_speeds(spec.base_spec, step_length)
    n = sample_count(spec.get("duration"), step_length)
    period = 2 * (base.size - 1)
    j = np.arange(n) % period
    return base[np.where(j < base.size, j, period - j)]
