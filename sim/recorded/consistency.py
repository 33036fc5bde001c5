"""The import's consistency checks: what a recorded file must satisfy, whatever its config says of it.

The cleaning (:mod:`sim.recorded.cleaning`) masks samples one at a time; these checks read a
whole file, from what the cleaning measured before any mask (each recording's
:class:`~sim.recorded.cleaning.PairReport`), and either refuse it (:class:`ConsistencyError`,
exit 2) or say what the cleaning did to it (:func:`file_warnings`, one line each on the terminal):

- **units** (:func:`units_slope`): the gap changes as the speeds say, Δgap = ∫(v_L − v) dt. The
  slope of Δgap against ∫(v_L − v) dt over the file's
  :data:`~sim.recorded.cleaning.GAP_WINDOW` s windows is the weighted median of the windows'
  ratios (weights |∫(v_L − v) dt|: the least-absolute-deviations line through the origin, which a
  few glitched windows do not move). It must lie in :data:`UNITS_BAND`. A speed unit mistake
  scales it by the units' ratio (m/s read as km/h: 3.6), a gap unit mistake by the inverse (m read
  as ft: 0.30); the refusal names the likeliest mistake (:func:`unit_mistake`). A file with less
  than :data:`UNITS_MIN_CHANGE` m of |∫(v_L − v) dt| (steady following) cannot tell: it passes,
  with a warning. (Speeds and gap both off by the same factor, or km/h read as m/s together with
  ft read as m, ×1.097, keep the slope near 1: no check on the gap can see them.)
- **unit switches**: a speed that changes faster than :data:`~sim.recorded.cleaning.MAX_ACCEL` and
  stays at a level a ratio of two speed units away (×3.6: m/s then km/h, within
  :data:`SWITCH_TOLERANCE`) changes its unit within the recording.
- **impossible samples**: masked by the cleaning; with ``[recorded.cleaning] impossible =
  "refuse"`` any one refuses the file (the pairs reader names its line).

``[recorded.cleaning] units_check = false`` turns the first two off (a gap not measured between
the two vehicles whose speeds the file gives, say).
"""
from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence

import numpy as np

from sim.config.specs import ConfigError
from sim.recorded.cleaning import GAP_WINDOW, Cleaning, PairReport, RecordedFile, SpeedJump, impossible_reason
from sim.recorded.spec import PAIRS_UNITS

UNITS_BAND = (0.8, 1.25)  # accepted slope of Δgap against ∫(v_L − v) dt (the shipped OpenACC files: 0.93 to 1.04)
UNITS_MIN_CHANGE = 10.0   # m, Σ|∫(v_L − v) dt| over a file's windows below which the slope cannot tell units apart
SWITCH_TOLERANCE = 0.05   # a speed jump within 5 % of a ratio of two speed units is a unit switch
MASK_WARN_SHARE = 0.05    # a mask rule taking more than this share of a file's gap samples is said on the terminal
DROP_WARN_SHARE = 0.25    # so is dropping more than this share of a file's recorded time (stretches under min_length)


class ConsistencyError(ConfigError):
    """A recorded file whose numbers contradict each other (or its config); the message names the file and what."""


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """The value where the cumulative weight (values sorted) first reaches half the total."""
    order = np.argsort(values, kind="stable")
    cum = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cum, cum[-1] / 2)])


def units_slope(reports: Sequence[PairReport]) -> tuple[float, float, int] | None:
    """(slope of Δgap against ∫(v_L − v) dt, Σ|∫(v_L − v) dt| m, windows) over every recording's gap windows;
    None when they hold less than :data:`UNITS_MIN_CHANGE` m of change."""
    windows = np.concatenate([r.gap_windows for r in reports]) if reports else np.zeros((0, 2))
    weight = np.abs(windows[:, 1]) if windows.size else np.zeros(0)
    use = weight > 0
    change = float(weight.sum())
    if change < UNITS_MIN_CHANGE:
        return None
    return weighted_median(windows[use, 0] / windows[use, 1], weight[use]), change, int(use.sum())


def unit_mistake(slope: float, declared: Mapping[str, str], keys: bool) -> str | None:
    """The likeliest unit mistake(s) behind a ``slope`` outside the band, in words, or None.

    ``declared``: the speed and gap units the file was read in; a file in speed unit s and gap
    unit g read as (s₀, g₀) gives slope (f(g₀)·f(s)) / (f(g)·f(s₀)), f the unit's SI factor
    (``sim.recorded.spec.PAIRS_UNITS``). Of the unit pairs within the band's factor of the
    measured slope, those changing the fewest units, then the closest (every one as close: m read
    as ft and ft/s read as m/s give the same slope), a declared non-SI unit's mistake first.
    ``keys``: name the ``recorded.units`` setting that fixes it (formats whose config states units).
    """
    speeds, gaps = PAIRS_UNITS["speed"], PAIRS_UNITS["gap"]
    s0, g0 = declared["speed"], declared["gap"]
    tolerance = math.log(UNITS_BAND[1])
    found = []
    for s, g in itertools.product(speeds, gaps):
        if (s, g) == (s0, g0):
            continue
        distance = abs(math.log(slope * gaps[g] * speeds[s0] / (gaps[g0] * speeds[s])))
        if distance < tolerance:
            si_doubted = (s != s0 and speeds[s0] == 1) or (g != g0 and gaps[g0] == 1)  # a default SI unit doubted: later
            found.append(((s != s0) + (g != g0), round(distance, 6), si_doubted, s, g))
    if not found:
        return None
    best = min(found)[:2]
    texts = []
    for _, _, _, s, g in sorted(f for f in found if f[:2] == best):
        parts = []
        if s != s0:
            parts.append(f"the speeds are in {s}, not {s0}" + (f' (set recorded.units.speed = "{s}")' if keys else ""))
        if g != g0:
            parts.append(f"the gap is in {g}, not {g0}" + (f' (set recorded.units.gap = "{g}")' if keys else ""))
        texts.append(" and ".join(parts))
    return "likely " + ", or ".join(texts)


def _switch(jump: SpeedJump) -> tuple[str, str] | None:
    """The two speed units whose ratio ``jump`` is (from, to), or None."""
    ratio = jump.after / jump.before
    for a, b in itertools.permutations(PAIRS_UNITS["speed"], 2):
        if abs(math.log(ratio * PAIRS_UNITS["speed"][b] / PAIRS_UNITS["speed"][a])) < math.log(1 + SWITCH_TOLERANCE):
            return a, b
    return None


def _recording(r: PairReport) -> str:
    """'run 'r1', vehicle 'car1'' or 'vehicle 'car1'' (the follower of an OpenACC pair)."""
    return (f"run {r.run!r}, " if r.run is not None else "") + f"vehicle {r.follower!r}"


def _column(kind: str, columns: Mapping[str, str]) -> str:
    """'column 'v' (speed)' where the format maps columns, else the kind."""
    return f"column {columns[kind]!r} ({kind})" if kind in columns else kind


def check_file(f: RecordedFile, cleaning: Cleaning, declared: Mapping[str, str], columns: Mapping[str, str],
               keys: bool) -> None:
    """Refuse ``f`` (:class:`ConsistencyError` naming it) where its gap and speeds disagree on the units, a speed
    changes its unit within a recording, or (``cleaning.impossible = "refuse"``) it holds an impossible sample.

    ``declared``: the speed and gap units it was read in; ``columns``: drivefed name → file column
    (named in the messages); ``keys``: the format's config states units (name ``recorded.units``).
    """
    if cleaning.impossible == "refuse":
        for r in f.reports:
            kinds = [k for k, n in r.impossible.items() if n]
            if kinds:
                raise ConsistencyError(f"{f.path}: {_recording(r)}, {_column(kinds[0], columns)}: "
                                       f"{r.impossible[kinds[0]]} impossible value(s) ({impossible_reason(kinds[0])}; "
                                       f'[recorded.cleaning] impossible = "refuse")')
    if not cleaning.units_check:
        return
    fix = ("check recorded.units and recorded.columns" if keys else "check the file") + \
        ", or set [recorded.cleaning] units_check = false"
    for r in f.reports:
        for jump in r.jumps:
            units = _switch(jump)
            if units:
                raise ConsistencyError(
                    f"{f.path}: {_recording(r)}, {_column(jump.kind, columns)}: at {jump.time:g} s the speed jumps from "
                    f"{jump.before:.3g} to {jump.after:.3g} m/s and stays there (×{jump.after / jump.before:.3g}, as "
                    f"from {units[0]} to {units[1]}): its unit changes within the recording; {fix}")
    measured = units_slope(f.reports)
    if measured is None:
        return
    slope, change, windows = measured
    if UNITS_BAND[0] <= slope <= UNITS_BAND[1]:
        return
    if slope < 0:
        why = "the gap shrinks as ∫(v_L − v) dt grows: speed and leader_speed likely swapped"
    else:
        why = unit_mistake(slope, declared, keys) or "no unit mistake explains it: check what the columns hold"
    raise ConsistencyError(
        f"{f.path}: the gap changes {slope:.3g} times as fast as ∫(v_L − v) dt says (the robust slope over "
        f"{windows} windows of {GAP_WINDOW:g} s, {change:.0f} m of change; accepted {UNITS_BAND[0]:g} to {UNITS_BAND[1]:g}, "
        f"the gap and the speeds in the units read): {why}; {fix}")


def file_warnings(f: RecordedFile, cleaning: Cleaning) -> list[str]:
    """What the terminal says of ``f`` beyond the manifest's counts: impossible samples masked, a rule that
    masked more than :data:`MASK_WARN_SHARE` of a column, more than :data:`DROP_WARN_SHARE` of the recorded
    time dropped, a units check that could not tell."""
    reports = f.reports
    out = []
    samples: dict[str, int] = {}
    for r in reports:
        for kind, n in r.samples.items():
            samples[kind] = samples.get(kind, 0) + n
    for kind in samples:
        n = sum(r.impossible.get(kind, 0) for r in reports)
        if n:
            out.append(f"{f.path}: masked {n} impossible {kind} sample(s) of {samples[kind]} "
                       f"({impossible_reason(kind)}; import.files.{f.stem}.pairs[].impossible in the manifest)")
    gap_samples = samples.get("gap", 0) - sum(r.impossible.get("gap", 0) for r in reports)
    for rule in ("rate", "drift"):
        n = sum(r.masked.get(rule, 0) for r in reports)
        if gap_samples and n > MASK_WARN_SHARE * gap_samples:
            out.append(f"{f.path}: the {rule} rule masked {n} of {gap_samples} gap samples ({100 * n / gap_samples:.0f} %): "
                       f"the gap and the speeds disagree there (docs/own-data.md, the cleaning)")
    dropped = sum(r.dropped_seconds for r in reports)
    usable = dropped + sum(r.kept_seconds for r in reports)  # s of rows with every column known after the masks
    if usable and dropped > DROP_WARN_SHARE * usable:
        out.append(f"{f.path}: dropped {dropped:.1f} of its {usable:.1f} s of clean rows: "
                   f"{sum(r.dropped_fragments for r in reports)} stretch(es) shorter than min_length {cleaning.min_length:g} s")
    if cleaning.units_check and units_slope(reports) is None:
        out.append(f"{f.path}: the units check cannot tell: the speeds differ too little (less than "
                   f"{UNITS_MIN_CHANGE:g} m of |∫(v_L − v) dt| over its windows of {GAP_WINDOW:g} s)")
    return out


def no_segment_reasons(f: RecordedFile, car: str, columns: Mapping[str, str]) -> list[str]:
    """Why ``car``'s recordings in ``f`` left no segment of ``min_length``: per recording, what split or emptied
    it (time gaps, empty cells, masks by rule) and the longest stretch the cleaning left."""
    above = f.import_details.get("time_gap_above")
    out = []
    for r in f.reports:
        if r.follower != car:
            continue
        parts = []
        if r.time_gaps:
            parts.append(f"{r.time_gaps} time step(s) {f'above {above:g} s ' if above else ''}split it into "
                         f"{r.time_gaps + 1} pieces")
        parts += [f"{_column(kind, columns)} empty in {n} of {r.rows} rows" for kind, n in r.empty.items() if n]
        parts += [f"{n} impossible {kind} value(s) masked" for kind, n in r.impossible.items() if n]
        parts += [f"the {rule} rule masked {n} gap samples" for rule, n in r.masked.items() if n]
        out.append(f"{f.path.name}, {_recording(r)}: {'; '.join(parts + [f'its longest clean stretch {r.longest:.1f} s'])}")
    return out
