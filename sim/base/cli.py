"""What every command line of the project shares: one ``error:`` line, exit codes, signals.

Exit status: 0 done, 2 bad input, 1 a failure (simulation, or results that cannot be
written: :class:`sim.base.atomic.WriteError`), 130 interrupted (SIGINT), 143 terminated
(SIGTERM). :func:`run_main` maps the two signals to one line each (:mod:`sim.base.signals`:
SIGTERM is raised as :class:`Terminated` in the main thread, so cleanup runs as for SIGINT,
and a signal whose exception was lost on its way still ends the command);
:func:`exit_command` ends the process without a silent window after the last line.
"""
from __future__ import annotations

import atexit
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

from tqdm import tqdm

from sim.base import signals
from sim.base.signals import SIGNAL_STATUS, SIGNALS, Terminated

__all__ = ["Terminated", "exit_command", "fail", "run_each", "run_main"]

_status: list[int] = []  # the exit status of the command, once its body has finished


def fail(message: str, code: int) -> int:
    """Print ``error: message`` (one line, above any progress bar) and return ``code``."""
    tqdm.write(f"error: {message}", file=sys.stderr)
    return code


def _ended_by(signum: int) -> int:
    return fail(signals.signal_line(signum), SIGNAL_STATUS[signum])


def run_main(body: Callable[[], int]) -> int:
    """``body()``, with SIGINT → one line, exit 130, and SIGTERM → one line, exit 143.

    A signal whose exception ``body`` never saw (lost on its way: :mod:`sim.base.signals`) or
    that arrives as it returns ends a command that succeeded so too, the line naming the
    results that are complete; a command that failed keeps its status and its one line.
    """
    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
        try:
            return body()
        except KeyboardInterrupt:
            return _ended_by(signal.SIGINT)
        except Terminated:
            return _ended_by(signal.SIGTERM)
    del _status[:]
    signals.begin_command()
    previous = {signal.SIGTERM: signal.signal(signal.SIGTERM, signals.on_signal)}
    if signal.getsignal(signal.SIGINT) in (signal.default_int_handler, _on_late_signal):  # not ignored (a background job)
        previous[signal.SIGINT] = signal.signal(signal.SIGINT, signals.on_signal)
    code, told = 1, True  # told: the command's one line about a signal is out (or an exception is on its way)
    try:
        signals.start_raising()
        code = body()
        signals.stop_raising()
        told = False
    except KeyboardInterrupt:
        signals.stop_raising()
        code = _ended_by(signal.SIGINT)
    except Terminated:
        signals.stop_raising()
        code = _ended_by(signal.SIGTERM)
    finally:
        signals.stop_raising()  # from here a signal is recorded, not raised: it is answered below
        code, told = _answer_recorded(code, told)
        for signum, handler in previous.items():  # a signal from here on goes to the handler before (exit_command's)
            signal.signal(signum, handler)
        code, told = _answer_recorded(code, told)  # one taken while they were put back
        signals.end_command()
    return code


def _answer_recorded(code: int, told: bool) -> tuple[int, bool]:
    """(status, told) once a recorded signal is answered: a command that succeeded ends as the signal says."""
    signum = signals.received()
    if not told and code == 0 and signum is not None:
        _status[:] = [SIGNAL_STATUS[signum]]
        code, told = _ended_by(signum), True
    _status[:] = [code]
    return code, told


def exit_command(main: Callable[[], int]) -> NoReturn:
    """End a command's process with ``main()``'s status (its ``__main__``: ``exit_command(main)``,
    ``main`` calling :func:`run_main`).

    Python's teardown after the last line takes seconds when torch is loaded (measured here:
    1-4 s freeing modules and native pools), and from the middle of it on a SIGINT/SIGTERM
    kills the process without a word, though the work is done. So the process ends once its
    threads are done, the exit functions (``atexit``: logging, multiprocessing,
    ``weakref.finalize``) have run and its output is flushed, without the rest of the
    teardown (what is left is memory); and a SIGINT/SIGTERM from here on, as before
    :func:`run_main` began, ends it at once: a command that succeeded (or had not begun)
    exits 130/143 with the line of :func:`sim.base.signals.signal_line`, naming the results
    it wrote complete, one that failed keeps its status and its one line.
    """
    for signum in SIGNALS:
        if signal.getsignal(signum) is not signal.SIG_IGN:
            signal.signal(signum, _on_late_signal)
    try:
        code = main()
    except SystemExit as exc:  # argparse: --help, a usage error (its message printed)
        if exc.code is not None and not isinstance(exc.code, int):
            raise
        code = exc.code or 0
    _status[:] = [code]
    for thread in threading.enumerate():  # what Python waits for at exit
        if thread is not threading.current_thread() and not thread.daemon:
            thread.join()
    atexit._run_exitfuncs()
    _flush()
    os._exit(code)


def _flush() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can reach it
            pass


def _on_late_signal(signum, frame) -> None:
    code = _status[0] if _status else 0
    if code == 0:
        code = _ended_by(signum)
    _flush()
    os._exit(code)


def run_each(paths: Sequence[Path], one: Callable[[Path], tuple[int, str]], jobs: int = 1, desc: str = "",
             alone: Callable[[Path], bool] | None = None) -> int:
    """Run ``one(path) -> (exit status, line)`` for each path and return the first failure's status
    (in the order given; 0 if none). A success's line goes to stdout, a failure's as ``error:``.

    ``jobs = 1``: in order, in this process, stopping at the first failure. ``jobs > 1``: on that
    many worker processes (:func:`sim.base.pool.worker_pool`, each path to the next free worker);
    every path runs, the workers draw no progress bars and this process draws one over the paths
    (named ``desc``). A worker that raises or dies fails its path with status 1. The paths for
    which ``alone(path)`` is true (work that must not share the machine, e.g. a Flower federation)
    run after the others, one at a time in this process.
    """
    if jobs <= 1 or len(paths) <= 1:
        for path in paths:
            signals.new_item()
            code, line = one(path)
            if code:
                return fail(line, code)
            print(line)
        return 0
    from sim.base.pool import worker_pool
    from sim.base.progress import quiet

    def task(path: Path) -> tuple[int, str]:
        quiet()
        return one(path)

    later = [p for p in paths if alone is not None and alone(p)]
    shared = [p for p in paths if p not in later]
    codes: dict[Path, int] = {}
    workers = min(jobs, len(shared))
    with tqdm(total=len(paths), unit="config", desc=f"{desc}{': ' if desc else ''}{workers} processes") as bar:
        def on_done(path: Path, status: str, value) -> None:
            code, line = value if status == "ok" else (1, f"{path}: {value}")
            codes[path] = code
            if code:
                fail(line, code)
            else:
                bar.write(line, file=sys.stdout)
            bar.update()

        if shared:
            worker_pool(shared, jobs, on_done, task)
        for path in later:
            on_done(path, "ok", one(path))
    return next((codes[p] for p in paths if codes.get(p)), 0)
