"""Atomic writes: a reader sees the old file (or folder) or the new one, never half of one.

Every file the project writes under ``results/`` goes through these two functions, so a
failing run leaves the previous results intact (DESIGN.md, "Errors").
"""
from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path


def _umask() -> int:
    """The process umask (read by setting and restoring it: there is no getter)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder and ``os.replace``.

    Text is written as UTF-8 with ``\\n`` line endings exactly as given.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; results are for everyone to read
        if isinstance(data, str):
            with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
                fh.write(data)
        else:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def replace_folder(folder: Path, fill: Callable[[Path], None]) -> None:
    """Replace ``folder`` by a new one that ``fill(staging)`` populates.

    ``fill`` writes into a hidden staging folder beside ``folder``; only when it returns is
    the old folder moved aside, the new one renamed in and the old one deleted. If ``fill``
    raises, the staging folder is removed and ``folder`` is untouched. If the process dies
    between the two renames, the previous folder survives as ``.<name>.old-*``.
    """
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.tmp-"))
    old = staging.with_name(staging.name.replace(".tmp-", ".old-", 1))
    try:
        os.chmod(staging, 0o777 & ~_umask())  # mkdtemp makes 0700
        fill(staging)
        if folder.exists():
            os.replace(folder, old)
        os.replace(staging, folder)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        if old.exists() and not folder.exists():
            os.replace(old, folder)
        raise
    shutil.rmtree(old, ignore_errors=True)
