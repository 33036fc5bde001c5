"""Cleaning of recorded car-following data, whatever the file layout it came from.

One *recording* is a follower behind its leader: leader speed, follower speed and
bumper-to-bumper gap on a regular time grid (missing cells NaN), optionally in several
*pieces* (stretches the file's own time steps leave apart). :func:`clean_recording` turns
it into clean :class:`Segment`\\ s, with the same rules for every format
(:mod:`sim.recorded.openacc`, :mod:`sim.recorded.pairs_format`):

1. a gap sample is *masked* (made missing) when the speeds contradict it: on either step
   beside it |d(gap)/dt − (v_L − v)| > ``rate_tolerance`` (m/s; sawtooth ramps and
   jumps), or it sits more than ``drift_tolerance`` m off the running median
   (``drift_window`` s) of gap − ∫(v_L − v) dt (slow drift passes, glitches do not);
2. interior runs of missing cells ≤ ``max_fill`` s are linearly interpolated; longer runs
   (and runs at the ends) split the recording into segments;
3. segments shorter than ``min_length`` s (or 2 rows) are dropped.

``[recorded.cleaning]`` of a config overrides the :class:`Cleaning` defaults (``inf`` turns
a mask rule off: data cleaned before, or simulated).

Every count goes into :class:`PairReport`. :func:`segment_columns` turns a segment into the
dataset columns of ``sim.datasets.recorder.COLUMNS``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

KINDS = ("leader_speed", "speed", "gap")  # the columns every recording has
OPTIONAL_KINDS = ("accel", "leader_accel")  # recorded accelerations, when a format gives them


@dataclass(frozen=True)
class Cleaning:
    """Defect handling of :func:`clean_recording` (see the module docstring)."""

    max_fill: float = 1.0         # s, longest interior run of missing cells interpolated
    min_length: float = 30.0      # s, shortest segment kept
    rate_tolerance: float = 3.0   # m/s, |d(gap)/dt − Δv| above this masks both samples of the step
    drift_tolerance: float = 2.0  # m, |e − median(e)| above this masks, e = gap − ∫Δv dt
    drift_window: float = 10.0    # s, window of that running median

    @classmethod
    def of(cls, overrides) -> "Cleaning":
        """The defaults with ``overrides`` ((field, value) pairs, ``RecordedSpec.cleaning``) applied."""
        return cls(**dict(overrides))

    def as_dict(self) -> dict[str, float]:
        return {"max_fill": self.max_fill, "min_length": self.min_length, "rate_tolerance": self.rate_tolerance,
                "drift_tolerance": self.drift_tolerance, "drift_window": self.drift_window}


@dataclass(frozen=True)
class Segment:
    """A clean stretch of one recording: arrays of shape (rows,), row k at ``start + k·dt`` (file time, s).

    ``accel``/``leader_accel`` (m/s²) are the recorded accelerations when the format gives
    them (None: :func:`segment_columns` derives them from the speeds). ``position`` is the
    follower's place in its platoon (2 = first follower), None when the format does not say.
    """

    follower: str
    leader: str
    position: int | None
    index: int     # segment number within the recording, 0-based in time order
    start: float
    leader_speed: np.ndarray
    speed: np.ndarray
    gap: np.ndarray
    accel: np.ndarray | None = None
    leader_accel: np.ndarray | None = None

    @property
    def rows(self) -> int:
        return int(self.speed.size)


@dataclass(frozen=True)
class PairReport:
    """What cleaning did to one recording (counts of grid cells/samples, seconds).

    ``time_gaps``: how many of the file's own time steps split the recording into pieces
    (None for a format whose files are one grid, as OpenACC).
    """

    follower: str
    leader: str
    position: int | None
    rows: int
    cells_interpolated: dict[str, int]  # column kind (leader_speed, speed, gap, ...) -> cells filled
    masked: dict[str, int] = field(default_factory=dict)  # rule (rate, drift) -> gap samples masked
    segments: int = 0
    dropped_fragments: int = 0
    dropped_seconds: float = 0.0
    kept_seconds: float = 0.0
    run: str | None = None
    time_gaps: int | None = None

    def as_dict(self) -> dict:
        out = {"follower": self.follower, "leader": self.leader, "position": self.position, "rows": self.rows,
               "cells_interpolated": dict(self.cells_interpolated), "masked": dict(self.masked),
               "segments": self.segments, "dropped_fragments": self.dropped_fragments,
               "dropped_seconds": round(self.dropped_seconds, 3), "kept_seconds": round(self.kept_seconds, 3)}
        if self.run is not None:
            out["run"] = self.run
        if self.time_gaps is not None:
            out["time_gaps"] = self.time_gaps
        return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of every run of True in ``mask``."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def fill_short(x: np.ndarray, max_cells: int) -> tuple[np.ndarray, int]:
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
    """Gap samples the speeds contradict (bool array) and how many each rule masked.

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


def clean_recording(pieces: list[tuple[float, dict[str, np.ndarray]]], dt: float, cleaning: Cleaning, *,
                    follower: str, leader: str, position: int | None, run: str | None = None,
                    time_gaps: int | None = None) -> tuple[list[Segment], PairReport]:
    """Clean one recording into segments (module docstring) and report what was done.

    ``pieces``: (start time s, columns) per stretch on the ``dt`` grid; columns hold the
    :data:`KINDS` arrays and optionally the :data:`OPTIONAL_KINDS` ones, NaN where missing.
    Segments are numbered in piece order, then time order.
    """
    max_cells = int(round(cleaning.max_fill / dt))
    min_rows = max(2, int(round(cleaning.min_length / dt)))  # a dataset has at least 2 rows
    kinds = KINDS + tuple(k for k in OPTIONAL_KINDS if k in pieces[0][1])
    segments: list[Segment] = []
    cells = dict.fromkeys(kinds, 0)
    masked_total = {"rate": 0, "drift": 0}
    rows = dropped = dropped_rows = kept_rows = 0
    for start, cols in pieces:
        mask, masked = glitch_mask(cols["gap"], cols["leader_speed"], cols["speed"], dt, cleaning)
        for rule, n in masked.items():
            masked_total[rule] += n
        raw = dict(cols, gap=np.where(mask, np.nan, cols["gap"]))
        filled = {}
        for k in kinds:
            filled[k], n = fill_short(raw[k], max_cells)
            cells[k] += n
        ok = np.logical_and.reduce([np.isfinite(filled[k]) for k in kinds])
        rows += int(ok.size)
        for a, b in _runs(ok):
            if b - a < min_rows:
                dropped += 1
                dropped_rows += b - a
                continue
            extra = {k: filled[k][a:b] for k in OPTIONAL_KINDS if k in kinds}
            segments.append(Segment(follower=follower, leader=leader, position=position, index=len(segments),
                                    start=float(start + a * dt), leader_speed=filled["leader_speed"][a:b],
                                    speed=filled["speed"][a:b], gap=filled["gap"][a:b], **extra))
            kept_rows += b - a
    # cells filled inside kept segments only would be the stricter count; these are all fills of the recording
    report = PairReport(follower=follower, leader=leader, position=position, rows=rows, cells_interpolated=cells,
                        masked=masked_total, segments=len(segments), dropped_fragments=dropped,
                        dropped_seconds=dropped_rows * dt, kept_seconds=kept_rows * dt, run=run, time_gaps=time_gaps)
    return segments, report


def segment_columns(seg: Segment, dt: float) -> dict[str, np.ndarray]:
    """The dataset columns (``sim.datasets.recorder.COLUMNS``) of one segment, time from 0.

    Unless the segment holds recorded accelerations: leader_accel[k] = (vL[k+1] − vL[k])/dt,
    the leader's uniform acceleration over [t_k, t_k+1] (last row repeats), as the engine
    logs it; accel[k] = (v[k] − v[k−1])/dt, the follower's acceleration over the step that
    ended at t_k (what the engine logs for a controller without its own ``accel``; known at
    t_k, so it never leaks the next-step target); row 0 repeats row 1. Positions integrate
    the recorded speeds (trapezoid, the engine's ballistic update): pos[0] = 0,
    leader_pos[0] = gap[0] (the leader's rear bumper, length unknown), so leader_pos − pos
    is the integrated-speed gap and its difference to ``gap`` the recording's drift.
    """
    vl, v, g = seg.leader_speed, seg.speed, seg.gap
    if seg.leader_accel is not None:
        leader_accel = seg.leader_accel
    else:
        la = np.diff(vl) / dt
        leader_accel = np.append(la, la[-1])
    if seg.accel is not None:
        accel = seg.accel
    else:
        fa = np.diff(v) / dt
        accel = np.concatenate([[fa[0]], fa])
    pos = np.concatenate([[0.0], np.cumsum((v[:-1] + v[1:]) / 2 * dt)])
    leader_pos = g[0] + np.concatenate([[0.0], np.cumsum((vl[:-1] + vl[1:]) / 2 * dt)])
    return {"time": np.arange(v.size) * dt, "leader_speed": vl, "leader_accel": leader_accel, "speed": v,
            "accel": accel, "gap": g, "leader_pos": leader_pos, "pos": pos}


@dataclass(frozen=True)
class RecordedFile:
    """One recorded file as its format's adapter read and cleaned it: what :mod:`sim.recorded.importer` needs.

    ``cars``: every vehicle name the file mentions (followers and leaders); ``samples``: the
    recorded rows, ``duration`` (s) the recorded time; ``details``: the format's own
    manifest fields of the file (``scenarios.<stem>``), ``import_details`` those of
    ``import.files.<stem>``; ``missing_rows``: grid rows the file skips (filled as missing cells).
    ``locations``: filled by formats that name each car on its rows (pairs); such a car
    without training data is refused there instead of being left out (:func:`sim.recorded.importer.load_recorded`).
    ``settings``: the known conditions of each car in this file (:mod:`sim.recorded.settings`: the ACC
    headway setting, ``None`` when the file does not say it for that car); absent = unknown.
    """

    path: Path
    sha256: str
    stem: str
    cars: tuple[str, ...]
    samples: int
    duration: float
    missing_rows: int
    segments: tuple[Segment, ...]
    reports: tuple[PairReport, ...]
    details: dict = field(default_factory=dict)
    import_details: dict = field(default_factory=dict)
    locations: dict[str, str] = field(default_factory=dict)  # car -> where the file first names it ("line 2, column 'id'")
    settings: dict[str, str | None] = field(default_factory=dict)  # car -> its ACC headway setting (sim.recorded.settings), None unknown
