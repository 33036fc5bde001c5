"""Cleaning of recorded car-following data, whatever the file layout it came from.

One *recording* is a follower behind its leader: leader speed, follower speed and
bumper-to-bumper gap on a regular time grid (missing cells NaN), optionally in several
*pieces* (stretches the file's own time steps leave apart). :func:`clean_recording` turns
it into clean :class:`Segment`\\ s, with the same rules for every format
(:mod:`sim.recorded.openacc`, :mod:`sim.recorded.pairs_format`):

0. a sample no car can record is *impossible* (:func:`impossible_samples`: a negative gap or
   speed, a speed above :data:`MAX_SPEED`, an acceleration beyond :data:`MAX_ACCEL`) and is
   masked, whatever the column (``impossible = "refuse"`` refuses the file instead);
1. a gap sample is *masked* (made missing) when the speeds contradict it: on either step
   beside it |d(gap)/dt − (v_L − v)| > ``rate_tolerance`` (m/s; sawtooth ramps and
   jumps), or it sits more than ``drift_tolerance`` m off the running median
   (``drift_window`` s) of gap − ∫(v_L − v) dt (slow drift passes, glitches do not);
2. interior runs of missing cells ≤ ``max_fill`` s are linearly interpolated; longer runs
   (and runs at the ends) split the recording into segments;
3. segments shorter than ``min_length`` s (or 2 rows) are dropped.

``[recorded.cleaning]`` of a config overrides the :class:`Cleaning` defaults (``inf`` turns
a mask rule off: data cleaned before, or simulated).

Every count goes into :class:`PairReport`, with what the consistency checks of
:mod:`sim.recorded.consistency` read from the recording before any mask (:func:`gap_windows`,
:func:`speed_jumps`). :func:`segment_columns` turns a segment into the dataset columns of
``sim.datasets.recorder.COLUMNS``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

KINDS = ("leader_speed", "speed", "gap")  # the columns every recording has
OPTIONAL_KINDS = ("accel", "leader_accel")  # recorded accelerations, when a format gives them
MAX_SPEED = 100.0  # m/s (360 km/h): a recorded speed above it is impossible
MAX_ACCEL = 20.0   # m/s² (≈ 2 g): a recorded acceleration beyond it is impossible (a speed step faster: speed_jumps)
IMPOSSIBLE = ("mask", "refuse")  # what ``Cleaning.impossible`` may say
MOSTLY_IMPOSSIBLE = 0.5  # a file whose column has more than this share of impossible values is refused, not masked
GAP_WINDOW = 10.0  # s, the windows over which gap_windows compares Δgap with ∫(v_L − v) dt
JUMP_WINDOW = 0.5  # s, the stretch each side of an impossible speed step whose medians speed_jumps compares
JUMP_RATIO = 1.3   # speed_jumps keeps a step whose medians differ by more than this factor (a lone spike: ~1)


@dataclass(frozen=True)
class Cleaning:
    """Defect handling of :func:`clean_recording` (see the module docstring)."""

    max_fill: float = 1.0         # s, longest interior run of missing cells interpolated
    min_length: float = 30.0      # s, shortest segment kept
    rate_tolerance: float = 3.0   # m/s, |d(gap)/dt − Δv| above this masks both samples of the step
    drift_tolerance: float = 2.0  # m, |e − median(e)| above this masks, e = gap − ∫Δv dt
    drift_window: float = 10.0    # s, window of that running median
    impossible: str = "mask"      # an impossible sample (rule 0): "mask" it, or "refuse" the file
    units_check: bool = True      # refuse a file whose gap and speeds disagree (sim.recorded.consistency)

    def __post_init__(self):
        if self.impossible not in IMPOSSIBLE:
            raise ValueError(f"impossible must be one of {' | '.join(map(repr, IMPOSSIBLE))}, got {self.impossible!r}")

    @classmethod
    def of(cls, overrides) -> "Cleaning":
        """The defaults with ``overrides`` ((field, value) pairs, ``RecordedSpec.cleaning``) applied."""
        return cls(**dict(overrides))

    def as_dict(self) -> dict[str, float | str | bool]:
        """The tolerances, and the two switches when they are not the defaults (the manifest's ``import.cleaning``)."""
        out: dict[str, float | str | bool] = {
            "max_fill": self.max_fill, "min_length": self.min_length, "rate_tolerance": self.rate_tolerance,
            "drift_tolerance": self.drift_tolerance, "drift_window": self.drift_window}
        default = Cleaning()
        out.update({k: getattr(self, k) for k in ("impossible", "units_check") if getattr(self, k) != getattr(default, k)})
        return out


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
    run: str | None = None  # the recording's run, when its format names runs

    @property
    def rows(self) -> int:
        return int(self.speed.size)


@dataclass(frozen=True)
class SpeedJump:
    """A speed step beyond :data:`MAX_ACCEL` after which the speed stays at another level.

    ``before``/``after``: medians (m/s) of the :data:`JUMP_WINDOW` s before and after the step at
    file time ``time`` (s); ``kind``: ``speed`` or ``leader_speed``.
    """

    kind: str
    time: float
    before: float
    after: float


@dataclass(frozen=True)
class PairReport:
    """What cleaning did to one recording (counts of grid cells/samples, seconds).

    ``time_gaps``: how many of the file's own time steps split the recording into pieces
    (None for a format whose files are one grid, as OpenACC). ``impossible``: samples masked
    by rule 0, per column kind (in the manifest when there are any). Not in the manifest: the
    recording's ``samples`` and ``empty`` cells per kind (grid cells with / without a value as
    read), the ``longest`` stretch (s) the cleaning left, dropped or kept, and what the
    consistency checks read before any mask: ``gap_windows`` ((n, 2): Δgap m and ∫(v_L − v) dt m
    over each :data:`GAP_WINDOW` s window, :func:`gap_windows`) and the ``jumps`` of
    :func:`speed_jumps`.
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
    impossible: dict[str, int] = field(default_factory=dict)  # column kind -> samples masked as impossible
    samples: dict[str, int] = field(default_factory=dict, compare=False)
    empty: dict[str, int] = field(default_factory=dict, compare=False)
    longest: float = field(default=0.0, compare=False)
    gap_windows: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), compare=False, repr=False)
    jumps: tuple[SpeedJump, ...] = field(default=(), compare=False)

    def as_dict(self) -> dict:
        out = {"follower": self.follower, "leader": self.leader, "position": self.position, "rows": self.rows,
               "cells_interpolated": dict(self.cells_interpolated), "masked": dict(self.masked),
               "segments": self.segments, "dropped_fragments": self.dropped_fragments,
               "dropped_seconds": round(self.dropped_seconds, 3), "kept_seconds": round(self.kept_seconds, 3)}
        if any(self.impossible.values()):
            out["impossible"] = {k: n for k, n in self.impossible.items() if n}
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


def impossible_samples(kind: str, x: np.ndarray) -> np.ndarray:
    """Where a column of ``kind`` (SI units) holds what no car records (bool array, NaN never): a negative
    gap or speed, a speed above :data:`MAX_SPEED`, an acceleration beyond ±:data:`MAX_ACCEL`."""
    with np.errstate(invalid="ignore"):
        if kind == "gap":
            return x < 0
        if kind in ("speed", "leader_speed"):
            return (x < 0) | (x > MAX_SPEED)
        return np.abs(x) > MAX_ACCEL


def impossible_reason(kind: str, value: float | None = None) -> str:
    """Why :func:`impossible_samples` calls a ``value`` (SI) of a column of ``kind`` impossible ("negative gap",
    "speed above 100 m/s", ...); without a value, every reason of that kind."""
    speeds = kind in ("speed", "leader_speed")
    if kind == "gap":
        return "negative gap"
    if speeds and value is not None:
        return "negative speed" if value < 0 else f"speed above {MAX_SPEED:g} m/s"
    if speeds:
        return f"negative speed or above {MAX_SPEED:g} m/s"
    return f"acceleration beyond ±{MAX_ACCEL:g} m/s²"


def _integral(dv: np.ndarray, dt: float) -> np.ndarray:
    """∫ dv dt from row 0 (trapezoid), NaN from the first missing value on."""
    return np.concatenate([[0.0], np.cumsum((dv[:-1] + dv[1:]) / 2 * dt)])


def gap_windows(gap: np.ndarray, leader_speed: np.ndarray, speed: np.ndarray, dt: float,
                window: float = GAP_WINDOW) -> np.ndarray:
    """(Δgap, ∫(v_L − v) dt) in m over consecutive ``window`` s windows, shape (n, 2).

    Windows lie within stretches where gap and both speeds are known (a window never spans a
    missing cell); with the gap in the same length unit as the speeds, Δgap ≈ ∫(v_L − v) dt.
    """
    n = max(1, int(round(window / dt)))
    dv = leader_speed - speed
    out = []
    for a, b in _runs(np.isfinite(gap) & np.isfinite(dv)):
        if b - a <= n:
            continue
        starts = np.arange(a, b - n, n)
        integral = _integral(dv[a:b], dt)
        out.append(np.column_stack([gap[starts + n] - gap[starts], integral[starts + n - a] - integral[starts - a]]))
    return np.concatenate(out) if out else np.zeros((0, 2))


def speed_jumps(kind: str, x: np.ndarray, dt: float, start: float) -> list[SpeedJump]:
    """Steps of a speed column faster than :data:`MAX_ACCEL` whose :data:`JUMP_WINDOW` s medians before and
    after differ by more than :data:`JUMP_RATIO` (a lone spike leaves them alike); ``start``: file time of row 0 (s)."""
    w = max(1, int(round(JUMP_WINDOW / dt)))
    with np.errstate(invalid="ignore"):
        steps = np.flatnonzero(np.abs(np.diff(x)) > MAX_ACCEL * dt)
    out = []
    for k in steps:
        before, after = x[max(0, k + 1 - w):k + 1], x[k + 1:k + 1 + w]
        if not (np.isfinite(before).any() and np.isfinite(after).any()):
            continue
        b, a = float(np.nanmedian(before)), float(np.nanmedian(after))
        if min(a, b) > 0 and max(a, b) / min(a, b) > JUMP_RATIO:
            out.append(SpeedJump(kind=kind, time=float(start + (k + 1) * dt), before=b, after=a))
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
    integral = _integral(dv_filled, dt)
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
    samples = dict.fromkeys(kinds, 0)
    empty = dict.fromkeys(kinds, 0)
    impossible = dict.fromkeys(kinds, 0)
    masked_total = {"rate": 0, "drift": 0}
    windows, jumps = [], []
    rows = dropped = dropped_rows = kept_rows = longest = 0
    for start, cols in pieces:
        cols = dict(cols)
        for k in kinds:
            known = np.isfinite(cols[k])
            samples[k] += int(known.sum())
            empty[k] += int((~known).sum())
            bad = impossible_samples(k, cols[k])
            if bad.any():
                impossible[k] += int(bad.sum())
                cols[k] = np.where(bad, np.nan, cols[k])
        windows.append(gap_windows(cols["gap"], cols["leader_speed"], cols["speed"], dt))
        jumps += [j for k in ("leader_speed", "speed") for j in speed_jumps(k, cols[k], dt, start)]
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
            longest = max(longest, b - a)
            if b - a < min_rows:
                dropped += 1
                dropped_rows += b - a
                continue
            extra = {k: filled[k][a:b] for k in OPTIONAL_KINDS if k in kinds}
            segments.append(Segment(follower=follower, leader=leader, position=position, index=len(segments),
                                    start=float(start + a * dt), leader_speed=filled["leader_speed"][a:b],
                                    speed=filled["speed"][a:b], gap=filled["gap"][a:b], run=run, **extra))
            kept_rows += b - a
    # cells filled inside kept segments only would be the stricter count; these are all fills of the recording
    report = PairReport(follower=follower, leader=leader, position=position, rows=rows, cells_interpolated=cells,
                        masked=masked_total, segments=len(segments), dropped_fragments=dropped,
                        dropped_seconds=dropped_rows * dt, kept_seconds=kept_rows * dt, run=run, time_gaps=time_gaps,
                        impossible=impossible, samples=samples, empty=empty, longest=longest * dt,
                        gap_windows=np.concatenate(windows), jumps=tuple(jumps))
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
    ``run_settings``: the same per (run, car), for a format whose files hold several runs
    (pairs with a ``run`` column): a segment takes its run's (:meth:`setting_of`).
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
    run_settings: dict[tuple[str, str], str | None] = field(default_factory=dict)  # (run, car) -> its setting in that run

    def setting_of(self, seg: Segment) -> str | None:
        """The headway setting ``seg``'s car drove in it: its run's when the file names runs, else the file's."""
        key = (seg.run, seg.follower)
        return self.run_settings[key] if key in self.run_settings else self.settings.get(seg.follower)
