"""Trajectory → dataset files: CSV rows per docs/ARCHITECTURE.md, manifest.json, atomic writes.

A dataset folder is written whole into a temp folder beside it and renamed into place,
so a run that fails part-way leaves the previous folder untouched and readers never see
a half-written one.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any, Mapping

from sim.engine import Trajectory

COLUMNS = ("time", "leader_speed", "leader_accel", "speed", "accel", "gap", "leader_pos", "pos")
# time in s to the ms; speeds m/s, accelerations m/s², gap and positions m to 1e-6
_FORMATS = ("%.3f",) + ("%.6f",) * (len(COLUMNS) - 1)


def results_dir() -> Path:
    """``$DRIVEFED_RESULTS`` or ``results/`` (relative to the working directory)."""
    return Path(os.environ.get("DRIVEFED_RESULTS", "results"))


def trajectory_csv(traj: Trajectory, follower: int | str = 0) -> str:
    """CSV text (header + one row per step) of one follower and the vehicle ahead of it."""
    i = traj.index(follower) if isinstance(follower, str) else int(follower)
    lead_pos = traj.leader_pos if i == 0 else traj.pos[:, i - 1]
    cols = (traj.time, traj.predecessor_speed(i), traj.predecessor_accel(i), traj.speed[:, i],
            traj.accel[:, i], traj.gap[:, i], lead_pos, traj.pos[:, i])
    out = io.StringIO()
    out.write(",".join(COLUMNS) + "\n")
    for row in zip(*(c.tolist() for c in cols)):
        out.write(",".join(f % (0.0 if abs(x) < 5e-7 else x) for f, x in zip(_FORMATS, row)) + "\n")
    return out.getvalue()


def write_text_atomic(path: Path, text: str) -> None:
    """Write one file via a temp file in the same folder and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_dataset(folder: Path, files: Mapping[str, str], manifest: Mapping[str, Any]) -> None:
    """Replace ``folder`` by one holding ``files`` (name → text) and ``manifest.json``.

    Everything is written into ``.<name>.tmp-*`` beside ``folder`` first; the old folder is
    moved aside, the new one renamed in, and the old one deleted. If this process dies
    between the two renames, the previous data survive as ``.<name>.old-*``.
    """
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:8]
    tmp = folder.parent / f".{folder.name}.tmp-{tag}"
    old = folder.parent / f".{folder.name}.old-{tag}"
    try:
        tmp.mkdir()
        for name, text in files.items():
            if "/" in name or name.startswith("."):
                raise ValueError(f"dataset file name {name!r} must be a plain name")
            (tmp / name).write_text(text, newline="")
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=False) + "\n")
        if folder.exists():
            os.replace(folder, old)
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not folder.exists():
            os.replace(old, folder)
        raise
    shutil.rmtree(old, ignore_errors=True)
