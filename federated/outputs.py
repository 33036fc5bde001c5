"""An experiment's outputs change together or not at all: one staging folder, one rename.

A user reads ``results/<exp>/{metrics.json, models/, figures/, report.md, replay.json}``.
Each of these is a symlink to ``.outputs/current/<name>``, and ``.outputs/current`` is a
symlink to one version folder ``.outputs/v-<token>/`` that holds them all::

    results/<exp>/metrics.json -> .outputs/current/metrics.json
    results/<exp>/.outputs/current -> v-k3j9x2
    results/<exp>/.outputs/v-k3j9x2/{metrics.json, models/, figures/, report.md, replay.json}

:func:`staged_outputs` gives a run a fresh staging folder ``.outputs/.staging-<token>/``
holding hard links to the current version's files (so what the run does not rewrite is
carried over; every writer replaces files via ``sim.base.atomic.write_atomic``, never in place,
so the current version is never touched). When the run's block ends, the staging folder
is renamed ``v-<token>`` and ``current`` is swapped to it with one ``os.replace`` of a
symlink: the single atomic step. A reader sees the old set or the new one. A signal the
command took before that step, its exception lost on the way, stops it there
(:func:`sim.base.signals.raise_if_signalled`); one arriving in it takes effect after it,
and the command's line says the results are complete.

Recovery from a kill at any instant: a staging folder is ``flock``-ed by its writer for
its whole life (the kernel drops the lock when the process dies); the next run that
commits, holding ``.outputs/lock``, removes every staging folder nobody holds, every
version ``current`` does not point at, and leftover temporary links. A results folder of
the older layout (real files) is converted on its first commit.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

from sim.base.atomic import WriteError, check_folder
from sim.base.signals import raise_if_signalled, results_complete

#: What a user reads in ``results/<exp>/``, each a symlink into the current version.
OUTPUTS = ("metrics.json", "models", "figures", "report.md", "replay.json")
FOLDER = ".outputs"


def check_writable(exp_dir: Path) -> None:
    """Pre-flight before the work: ``exp_dir/.outputs`` can be made and its lock file written.

    Raises :class:`sim.base.atomic.WriteError` naming the path and the OS reason.
    """
    exp_dir = Path(exp_dir)
    check_folder(exp_dir / FOLDER)
    lock = exp_dir / FOLDER / "lock"
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
        with open(lock, "a"):
            pass
    except OSError as exc:
        raise WriteError(lock, exc) from None


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _source(exp_dir: Path) -> Path | None:
    """The folder holding the current outputs: the current version, a legacy folder, or none."""
    current = exp_dir / FOLDER / "current"
    if current.is_dir():
        return current.resolve()
    return exp_dir if any((exp_dir / n).exists() and not (exp_dir / n).is_symlink() for n in OUTPUTS) else None


def _carry(source: Path | None, staging: Path) -> None:
    """Hard links (copies where a link is impossible) of the current outputs into ``staging``."""
    if source is None:
        return
    for name in OUTPUTS:
        src = source / name
        if src.is_dir():
            shutil.copytree(src, staging / name, symlinks=True, copy_function=_link_or_copy)
        elif src.is_file():
            _link_or_copy(str(src), str(staging / name))


def _new_staging(outputs: Path) -> tuple[Path, int]:
    """A fresh staging folder, ``flock``-ed by this process (retried if a cleanup took it first)."""
    while True:
        path = Path(tempfile.mkdtemp(dir=outputs, prefix=".staging-"))
        try:
            fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        except FileNotFoundError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if os.path.samestat(os.fstat(fd), os.stat(path)):
                os.chmod(path, 0o777 & ~_umask())  # mkdtemp makes 0700
                return path, fd
        except OSError:
            pass
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def _locked(outputs: Path) -> Iterator[None]:
    """Hold ``outputs/lock`` (one committer at a time); says so on stderr when it must wait."""
    lock = outputs / "lock"
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise WriteError(lock, exc) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"waiting for another run writing {outputs.parent} to finish ({lock})", file=sys.stderr, flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT/SIGTERM arriving inside the block take effect when it ends (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: caught.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for s in caught[:1]:
            signal.raise_signal(s)


def _remove_stale(outputs: Path, keep: set[str]) -> None:
    """Remove what a killed or finished run left: unheld staging folders, old versions, temp links."""
    for entry in outputs.iterdir():
        name = entry.name
        if name in keep or name in ("lock", "current"):
            continue
        if entry.is_symlink() or entry.is_file():
            entry.unlink(missing_ok=True)
        elif name.startswith(".staging-"):
            try:
                fd = os.open(entry, os.O_RDONLY | os.O_DIRECTORY)
            except FileNotFoundError:
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue  # a live run's staging folder
            else:
                shutil.rmtree(entry, ignore_errors=True)
            finally:
                os.close(fd)
        else:
            shutil.rmtree(entry, ignore_errors=True)


def _link_outputs(exp_dir: Path, version: Path) -> None:
    """Make each output present in ``version`` a symlink ``exp_dir/<name> -> .outputs/current/<name>``."""
    outputs = exp_dir / FOLDER
    for name in OUTPUTS:
        top, target = exp_dir / name, f"{FOLDER}/current/{name}"
        if not (version / name).exists() or (top.is_symlink() and os.readlink(top) == target):
            continue
        tmp = outputs / f".link-{name}"
        tmp.unlink(missing_ok=True)
        os.symlink(target, tmp)
        if top.is_dir() and not top.is_symlink():  # the older layout: move the real folder aside
            os.replace(top, outputs / f".legacy-{name}")
        os.replace(tmp, top)


@contextlib.contextmanager
def staged_outputs(exp_dir: Path) -> Iterator[Path]:
    """Yield a staging folder holding the current outputs; on a clean exit swap it in whole.

    The caller replaces what it produces (removing what it no longer writes). If the block
    raises, the staging folder is removed and the outputs are as they were. An OS failure
    raises :class:`sim.base.atomic.WriteError` naming the path.
    """
    exp_dir = Path(exp_dir)
    outputs = exp_dir / FOLDER
    check_writable(exp_dir)
    try:
        staging, fd = _new_staging(outputs)
    except OSError as exc:
        raise WriteError(outputs, exc) from None
    try:
        try:
            _carry(_source(exp_dir), staging)
        except OSError as exc:
            raise WriteError(staging, exc) from None
        yield staging
        with _locked(outputs):
            version = outputs / ("v-" + staging.name.removeprefix(".staging-"))
            tmp_link = outputs / f".current-{version.name}"
            try:
                with _signals_deferred():
                    raise_if_signalled()  # a signal whose exception was lost on the way: nothing swapped in
                    os.replace(staging, version)
                    staging = version
                    os.symlink(version.name, tmp_link)
                    os.replace(tmp_link, outputs / "current")  # the commit
                    _link_outputs(exp_dir, version)
                    results_complete(exp_dir)
                _remove_stale(outputs, keep={version.name})
            except OSError as exc:
                raise WriteError(exp_dir, exc) from None
    except BaseException:
        if staging.name.startswith(".staging-") or os.path.realpath(outputs / "current") != str(staging):
            shutil.rmtree(staging, ignore_errors=True)
        raise
    finally:
        os.close(fd)
