"""Folds over a vehicle's training recordings: what every choice made on training data holds out.

Everything drivefed chooses per vehicle (the residual scale c_r, the recalibration, the
novelty threshold, the fleet law's ω, the residual variance study) is scored on folds of the
vehicle's own *training* recordings, never on its test files. A recording is a training file,
or one run of a file that names runs (:meth:`federated.data.VehicleData.recordings`), so the same
recordings give the same folds whether they come in one file or in several:

- ``parts=None``: one fold per training recording, that recording held out (leave-one-out);
- ``parts=2``: two folds, the sorted training recordings alternating (even vs odd), each part
  held out in turn (fewer, larger folds where a fit per fold is costly);
- a vehicle with a single training recording: its first and second halves (each segment cut at
  its middle sample), each held out in turn.

A fold is ``(held-out name, fold training trajectories, held-out trajectories)``.
"""
from __future__ import annotations

from collections.abc import Sequence

from sim.datasets.trace import Trace

from federated.data import VehicleData

Fold = tuple[str, list[Trace], list[Trace]]


def half(traj: Trace, first: bool) -> Trace:
    """The first or second half of a trajectory (cut at sample T // 2)."""
    n = traj.rows // 2
    return traj.window(0, n) if first else traj.window(n, traj.rows)


def training_folds(vehicle: VehicleData, parts: int | None = None) -> list[Fold]:
    """The folds of ``vehicle``'s training recordings (see the module docstring); ``parts``: None or 2."""
    files = vehicle.recordings("train")
    if len(files) < 2:
        trajs = [t for ts in files.values() for t in ts]
        first, second = [half(t, True) for t in trajs], [half(t, False) for t in trajs]
        return [("first half", second, first), ("second half", first, second)]
    if parts is None:
        return [(held, [t for s, ts in files.items() if s != held for t in ts], files[held]) for held in files]
    if parts != 2:
        raise ValueError(f"parts must be None (one fold per recording) or 2, got {parts!r}")
    names = sorted(files)
    groups: Sequence[list[str]] = [names[0::2], names[1::2]]
    return [("+".join(held), [t for n in names if n not in held for t in files[n]], [t for n in held for t in files[n]])
            for held in groups]
