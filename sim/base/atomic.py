"""Atomic writes: a reader sees the old file (or folder) or the new one, never half of one.

Every file the project writes under ``results/`` goes through these two functions, so a
failing run leaves the previous results intact (DESIGN.md, "Errors"). An OS failure
(read-only folder, full disk, file-size limit, a file where a folder should be) is raised
as :class:`WriteError`, naming the path the caller asked for and the OS reason; every CLI
maps it to one line and exit status 1.
"""
from __future__ import annotations

import errno
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from sim.base.signals import raise_if_signalled, results_complete


class WriteError(OSError):
    """Writing ``path`` failed; ``str()`` is one line: the path and the OS reason.

    An :class:`OSError` (``errno``, ``strerror``, ``filename`` = the target path), so code
    catching ``OSError`` keeps working.
    """

    def __init__(self, path: Path | str, exc: OSError):
        super().__init__(exc.errno, exc.strerror or str(exc), str(path))
        self.path = Path(path)
        self.detail = exc.filename if exc.filename not in (None, str(path)) else None

    def __str__(self) -> str:
        where = f" ({self.detail})" if self.detail and self.errno == errno.ENOTDIR else ""
        return f"cannot write {self.path}: {self.strerror}{where}"


def check_folder(folder: Path) -> None:
    """Raise :class:`WriteError` if ``folder`` cannot be a folder: it or an ancestor is a file.

    Cheap pre-flight for CLIs, before the work whose result would be written there.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise WriteError(folder, NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(folder)))
    _check_parent(folder)


def _check_parent(target: Path) -> None:
    """``target``'s folder cannot be made when a file stands in its place (mkdir says only "File exists")."""
    parents = [p for p in target.parents if p.exists()][:1]
    if parents and not parents[0].is_dir():
        raise WriteError(target, NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(parents[0])))


def _umask() -> int:
    """The process umask (read by setting and restoring it: there is no getter)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder and ``os.replace``.

    Text is written as UTF-8 with ``\\n`` line endings exactly as given. An OS failure
    raises :class:`WriteError` and leaves ``path`` as it was.
    """
    path = Path(path)
    _check_parent(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise WriteError(path, exc) from None
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; results are for everyone to read
        if isinstance(data, str):
            with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
                fh.write(data)
        else:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise WriteError(path, exc) from None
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
    raises (or a signal the command took never arrived as an exception:
    :func:`sim.base.signals.raise_if_signalled`), the staging folder is removed and ``folder`` is
    untouched. If the process is killed, what it left (its staging folder; between the two
    renames the previous folder as ``.<name>.old-<pid>-*``) is recovered by the next call
    (:func:`recover_folder`). An OS failure (also inside ``fill``) raises :class:`WriteError`
    naming ``folder``.
    """
    folder = Path(folder)
    _check_parent(folder)
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        recover_folder(folder)
        staging = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.tmp-{os.getpid()}-"))
    except OSError as exc:
        raise WriteError(folder, exc) from None
    old = staging.with_name(staging.name.replace(".tmp-", ".old-", 1))
    try:
        os.chmod(staging, 0o777 & ~_umask())  # mkdtemp makes 0700
        fill(staging)
        raise_if_signalled()  # a signal whose exception was lost on the way: the folder stays as it was
        if folder.exists():
            os.replace(folder, old)
        os.replace(staging, folder)
        results_complete(folder)
    except BaseException as exc:
        shutil.rmtree(staging, ignore_errors=True)
        if old.exists() and not folder.exists():
            os.replace(old, folder)
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise WriteError(folder, exc) from None
        raise
    shutil.rmtree(old, ignore_errors=True)
