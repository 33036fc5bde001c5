"""Atomic writes: a reader sees the old file (or folder) or the new one, never half of one.

Every file the project writes under ``results/`` goes through these two functions, so a
failing run leaves the previous results intact (DESIGN.md, "Errors").
"""
from __future__ import annotations

import os
import re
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


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, someone else's
        return True
    return True


def recover_folder(folder: Path) -> None:
    """Undo what a process killed inside :func:`replace_folder` left beside ``folder``.

    Staging (``.<name>.tmp-<pid>-*``) and moved-aside (``.<name>.old-<pid>-*``) folders of
    a process that no longer runs (or of the format without a pid) are stale: if
    ``folder`` is missing, the newest stale ``.old-`` folder is the previous ``folder``
    (killed between the two renames) and is renamed back; every other stale one is
    removed. Those of a live process are left alone.
    """
    folder = Path(folder)
    pattern = re.compile(rf"\.{re.escape(folder.name)}\.(tmp|old)-(?:(\d+)-)?.+")
    stale = []
    for path in folder.parent.glob(f".{folder.name}.*"):
        m = pattern.fullmatch(path.name)
        if m and path.is_dir() and not (m.group(2) and _alive(int(m.group(2)))):
            stale.append((m.group(1), path))
    olds = sorted((p for kind, p in stale if kind == "old"), key=lambda p: p.stat().st_mtime)
    if olds and not folder.exists():
        os.replace(olds.pop(), folder)
    for _, path in stale:
        if path.exists() and path != folder:
            shutil.rmtree(path, ignore_errors=True)


def replace_folder(folder: Path, fill: Callable[[Path], None]) -> None:
    """Replace ``folder`` by a new one that ``fill(staging)`` populates.

    ``fill`` writes into a hidden staging folder beside ``folder``; only when it returns is
    the old folder moved aside, the new one renamed in and the old one deleted. If ``fill``
    raises, the staging folder is removed and ``folder`` is untouched. If the process is
    killed, what it left (its staging folder; between the two renames the previous folder
    as ``.<name>.old-<pid>-*``) is recovered by the next call (:func:`recover_folder`).
    """
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    recover_folder(folder)
    staging = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.tmp-{os.getpid()}-"))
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
