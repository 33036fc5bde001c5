"""A car-following trace: one follower behind one leader, the columns of a dataset CSV.

The one type for a car-following stretch everywhere in drivefed: a dataset file read back
(``federated.data``), a recorded test stretch a replay follows, a calibration track
(``sim.recorded.calibration``), a scoring window. What differs between them is only where
the numbers come from: :func:`as_trace` makes one from a one-follower run of the engine
(``sim.sumo.trajectory.Trajectory``, a platoon's (T, n) arrays), from a column mapping
(``sim.recorded.cleaning.segment_columns``) or from any object with those attributes.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from sim.config.arguments import ArgumentError

#: The car-following columns of a trace, in dataset order after ``time``
COLUMNS = ("leader_speed", "leader_accel", "speed", "accel", "gap")


@dataclass(frozen=True)
class Trace:
    """One follower behind one leader, arrays (rows,) in SI units, row k at ``time[k]`` s.

    ``leader_accel[k]`` (m/s²) is the leader's uniform acceleration over [t_k, t_k+1];
    ``accel[k]`` the follower's as its dataset logs it; ``gap`` bumper to bumper (m).
    ``vehicle``/``scenario`` name it ("" when it comes from no dataset), ``segment`` is its
    number within (vehicle, scenario) in time order (0 for a simulated run), ``setting`` the
    known ACC headway setting (``sim.recorded.settings``; None unknown), ``start`` (s) the
    file time of row 0 when it was cut from a longer recording and ``run`` the recording's run
    within its file, for a recorded format whose files name runs (None: the file is one recording).
    """

    vehicle: str
    scenario: str
    step_length: float
    time: np.ndarray
    leader_speed: np.ndarray
    leader_accel: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    gap: np.ndarray
    segment: int = 0
    setting: str | None = None
    start: float = 0.0
    run: str | None = None

    @property
    def rows(self) -> int:
        return int(self.speed.size)

    @property
    def recording(self) -> str:
        """The recording it belongs to: its scenario, or ``<scenario>/<run>`` when its file names runs."""
        return self.scenario if self.run is None else f"{self.scenario}/{self.run}"

    def window(self, a: int, b: int) -> "Trace":
        """Rows [a, b) as a trace of their own (``start`` moved by a steps)."""
        return Trace(self.vehicle, self.scenario, self.step_length, self.time[a:b],
                     *(getattr(self, c)[a:b] for c in COLUMNS), segment=self.segment, setting=self.setting,
                     start=self.start + a * self.step_length, run=self.run)


def as_trace(obj, scenario: str | None = None, step_length: float | None = None) -> Trace:
    """The :class:`Trace` of ``obj``: a Trace itself (renamed to ``scenario`` if given), a
    one-follower ``sim.sumo.trajectory.Trajectory`` (its (T, 1) columns; ``Trajectory.follower(name)``
    picks one of a platoon), a column mapping or any object with the :data:`COLUMNS` attributes.

    A mapping without ``time`` needs ``step_length`` (s); rows are then at k·step_length.
    """
    if isinstance(obj, Trace):
        return obj if scenario is None else dataclasses.replace(obj, scenario=scenario)
    mapping = isinstance(obj, Mapping)

    def get(key, default=None):
        return obj.get(key, default) if mapping else getattr(obj, key, default)

    names = get("follower_names")
    if names is not None and len(names) != 1:
        raise ValueError(f"a trace has one follower, got {len(names)} ({', '.join(names)}): "
                         "pick one of a platoon with Trajectory.follower(name)")
    columns = []
    for key in COLUMNS:
        x = np.asarray(get(key), dtype=np.float64)
        if x.ndim == 2 and x.shape[1] == 1:
            x = x[:, 0]
        if x.ndim != 1:
            raise ValueError(f"{key}: a trace has one follower, got an array of shape {x.shape} "
                             "(pick one of a platoon with Trajectory.follower(name))")
        columns.append(x)
    time = get("time")
    dt = get("step_length", step_length)
    if time is None:
        if dt is None:
            raise ValueError("a trace without a 'time' column needs its step_length (s)")
        time = np.arange(columns[0].size) * float(dt)
    time = np.asarray(time, dtype=np.float64)
    if dt is None:
        dt = float(time[1] - time[0]) if time.size > 1 else 0.0
    vehicle = names[0] if names is not None else get("vehicle", "")
    run = get("run")  # a recording's run (a string); an object's run() method is none
    return Trace(vehicle, scenario if scenario is not None else get("scenario", ""), float(dt), time, *columns,
                 segment=int(get("segment", 0)), setting=get("setting"), start=float(get("start", 0.0)),
                 run=run if isinstance(run, str) else None)


def _looks_like_trace(obj) -> bool:
    """Whether ``obj`` is one trace rather than a collection of them: a mapping of columns or an object with ``speed``."""
    return isinstance(obj, Mapping) or hasattr(obj, "speed")


def _described(obj) -> str:
    shape = getattr(obj, "shape", None)
    return "None" if obj is None else f"{type(obj).__name__}" + (f" of shape {shape}" if shape is not None else "")


def trace_argument(obj, argument: str, step_length: float | None = None) -> Trace:
    """:func:`as_trace` of a library function's argument, checked: :class:`~sim.config.arguments.ArgumentError`
    naming ``argument`` unless ``obj`` is one follower's trace with every column (:data:`COLUMNS`) of one
    length, at least 2 rows and finite values (``step_length``: as :func:`as_trace` takes it)."""
    mapping = isinstance(obj, Mapping)
    missing = [k for k in COLUMNS if (k not in obj if mapping else not hasattr(obj, k))]
    if missing:
        lacks = f" without {', '.join(missing)}" if _looks_like_trace(obj) else ""
        raise ArgumentError(argument, f"must be a trace (a sim.Trace, a one-follower sim.Trajectory, or a mapping of "
                                      f"the columns {', '.join(COLUMNS)}), got {_described(obj)}{lacks}")
    try:
        trace = as_trace(obj, step_length=step_length)
    except (ValueError, TypeError) as exc:
        raise ArgumentError(argument, str(exc)) from None
    for name in ("time", *COLUMNS):
        values = getattr(trace, name)
        if values.size != trace.rows:
            raise ArgumentError(argument, f"its columns differ in length: {name} has {values.size} rows, speed {trace.rows}")
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise ArgumentError(argument, f"{name}[{bad[0]}] is {values[bad[0]]}: a trace's values must be finite")
    if trace.rows < 2:
        raise ArgumentError(argument, f"has {trace.rows} row(s); a trace needs at least 2")
    return trace


def trace_list(obj, argument: str, step_length: float | None = None) -> list[Trace]:
    """One trace or a list (any iterable) of them as checked traces (:func:`trace_argument`; an item named
    ``argument[i]``); ArgumentError naming ``argument`` when it holds none."""
    if _looks_like_trace(obj) or not isinstance(obj, Iterable) or isinstance(obj, (str, bytes, np.ndarray)):
        return [trace_argument(obj, argument, step_length)]
    items = list(obj)
    if not items:
        raise ArgumentError(argument, "is empty: give at least one trace")
    return [trace_argument(x, f"{argument}[{i}]", step_length) for i, x in enumerate(items)]
