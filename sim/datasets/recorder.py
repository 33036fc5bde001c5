"""Trajectory → dataset files: CSV rows per docs/ARCHITECTURE.md, manifest.json, atomic writes.

A dataset folder is written whole into a temp folder beside it and renamed into place,
so a run that fails part-way leaves the previous folder untouched and readers never see
a half-written one.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from sim.base.atomic import replace_folder
from sim.base.paths import results_dir  # noqa: F401  (re-exported: where every command reads and writes)
from sim.sumo.trajectory import Trajectory

COLUMNS = ("time", "leader_speed", "leader_accel", "speed", "accel", "gap", "leader_pos", "pos")
# time in s to the ms; speeds m/s, accelerations m/s², gap and positions m to 1e-6
_FORMATS = ("%.3f",) + ("%.6f",) * (len(COLUMNS) - 1)
_ROW_FORMAT = ",".join(_FORMATS) + "\n"


def trajectory_csv(traj: Trajectory, follower: int | str = 0) -> str:
    """CSV text (header + one row per step) of one follower and the vehicle ahead of it."""
    i = traj.index(follower) if isinstance(follower, str) else int(follower)
    lead_pos = traj.leader_pos if i == 0 else traj.pos[:, i - 1]
    cols = (traj.time, traj.predecessor_speed(i), traj.predecessor_accel(i), traj.speed[:, i],
            traj.accel[:, i], traj.gap[:, i], lead_pos, traj.pos[:, i])
    return columns_csv(cols)


def columns_csv(cols) -> str:
    """CSV text of the eight :data:`COLUMNS` arrays (in that order), formatted as every dataset is."""
    values = np.column_stack(cols)
    values[np.abs(values) < 5e-7] = 0.0  # no "-0.000000"; one %-format per row (~2x faster than per value)
    return ",".join(COLUMNS) + "\n" + "".join(map(_ROW_FORMAT.__mod__, map(tuple, values.tolist())))


def write_dataset(folder: Path, files: Mapping[str, str], manifest: Mapping[str, Any]) -> None:
    """Replace ``folder`` by one holding ``files`` (name → text) and ``manifest.json``.

    The whole folder is swapped in at once (:func:`sim.base.atomic.replace_folder`): a failing
    run leaves the previous data intact.
    """
    for name in files:
        if "/" in name or name.startswith("."):
            raise ValueError(f"dataset file name {name!r} must be a plain name")

    def fill(staging: Path) -> None:
        for name, text in files.items():
            (staging / name).write_text(text, newline="")
        (staging / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=False) + "\n")

    replace_folder(Path(folder), fill)


def largest_first(configs: Sequence[Path]) -> list[Path]:
    """The configs ordered by the bytes of their experiment's datasets (``<results>/<stem>/data``),
    largest first, ties as given: on shared workers the longest work starts first."""
    def size(path: Path) -> int:
        folder = results_dir() / Path(path).stem / "data"
        return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) if folder.is_dir() else 0

    sizes = {Path(c): size(Path(c)) for c in configs}
    return sorted(sizes, key=lambda c: -sizes[c])
