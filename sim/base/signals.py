"""SIGINT and SIGTERM in a command: raised where the command is, and recorded.

A command (:func:`sim.base.cli.run_main`) takes both signals with one handler: while its body
runs, the handler raises (``KeyboardInterrupt``, :class:`Terminated`) in the main thread, so
cleanup (staging folders) runs as for Ctrl-C.

A signal's exception can be lost on its way. Python drops an exception raised while it runs
a finalizer or a garbage-collector or weakref callback (``Exception ignored in ...`` on
stderr, and the code that was running goes on), and a library's bare ``except:`` swallows
it. So the handler also records each signal: a step that cannot be undone (swapping results
in: :func:`federated.outputs.staged_outputs`, :func:`sim.base.atomic.replace_folder`) first
calls :func:`raise_if_signalled`, and the command looks at the record once its body returns.
A step that has swapped a results folder in says so (:func:`results_complete`): a signal
after it ends the command naming that folder complete (:func:`signal_line`).

State of the process's one command, main thread only; nothing here acts outside a command.
"""
from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: The exit status a signal ends a command with.
SIGNAL_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}

_received: list[int] = []  # the signals the command's handler took, in order of arrival
_complete: list[Path] = []  # the results folder swapped in whole by the command's current item (at most one)
_raising = False  # whether the handler raises (while the body runs) or only records (around it)
_unraisable_hooks: list = []  # sys.unraisablehook as it was before the command
_starting = False  # inside keeping_handlers' start(): a SystemExit there is a library's SIGTERM handler


class Terminated(BaseException):
    """SIGTERM, raised in the main thread."""


def interruption(signum: int) -> BaseException:
    """The exception a signal raises: ``KeyboardInterrupt`` for SIGINT, :class:`Terminated` for SIGTERM."""
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated()


def on_signal(signum, frame) -> None:
    """The command's handler: record ``signum``, and raise its exception while the body runs."""
    _received.append(signum)
    if _raising:
        raise interruption(signum)


def begin_command() -> None:
    """A command starts: nothing received, nothing complete; the handler only records until
    :func:`start_raising`. A signal's exception that Python drops (``Exception ignored in``) is
    not printed: it is recorded, and answered with the command's one line."""
    global _raising
    del _received[:], _complete[:]
    _raising = False
    _unraisable_hooks[:] = [sys.unraisablehook]
    sys.unraisablehook = _unraisable


def _unraisable(unraisable) -> None:
    if isinstance(unraisable.exc_value, (KeyboardInterrupt, Terminated)) and _received:
        return  # a signal's, recorded: answered by the command
    if _starting and isinstance(unraisable.exc_value, SystemExit):  # a library's SIGTERM handler, dropped
        _received.append(signal.SIGTERM)
        return
    (_unraisable_hooks[0] if _unraisable_hooks else sys.__unraisablehook__)(unraisable)


def start_raising() -> None:
    """The command's body begins: the handler raises; one the handler took already is raised now."""
    global _raising
    _raising = True
    raise_if_signalled()


def stop_raising() -> None:
    """The command's body is over: from now on the handler only records."""
    global _raising
    _raising = False


@contextmanager
def held() -> Iterator[None]:
    """A signal inside is recorded, not raised, and raised as the block ends: for native code
    that cannot take a Python exception. torch's import runs Python from C++ (pybind11) where
    an exception is ``std::terminate``: a SIGTERM raised there aborted the process (status -6,
    a C++ message, no line). Main thread only; elsewhere (and outside a command) it does nothing."""
    global _raising
    if threading.current_thread() is not threading.main_thread() or not _raising:
        yield
        return
    _raising = False
    try:
        yield
    finally:
        _raising = True
    raise_if_signalled()


def received() -> int | None:
    """The first signal the command took, if any."""
    return _received[0] if _received else None


def end_command() -> None:
    """The command is over: what it received is forgotten (what it completed is kept for its last words)."""
    stop_raising()
    del _received[:]
    if _unraisable_hooks:
        sys.unraisablehook = _unraisable_hooks.pop()


def keeping_handlers(start: Callable[[], T]) -> T:
    """``start()``, with the SIGINT/SIGTERM handlers put back as they were after it: for a library
    that installs its own as it starts. ``ray.init`` makes SIGTERM ``sys.exit(15)`` (``sys.exit(1)``
    once it has stopped the processes of the local instance it started), and keeps it so after
    ``ray.shutdown``: a command ended with status 15 or 1 and no line. A ``SystemExit`` out of
    ``start()``, or one Python dropped while ``start()`` ran (raised in a finalizer), is that
    handler at work: it is taken as the SIGTERM (recorded, raised as :class:`Terminated`)."""
    global _starting
    if threading.current_thread() is not threading.main_thread():
        return start()
    before = {signum: signal.getsignal(signum) for signum in SIGNALS}
    _starting = True
    try:
        started = start()
    except SystemExit:
        _received.append(signal.SIGTERM)
        raise Terminated() from None
    finally:
        _starting = False
        for signum, handler in before.items():
            if handler is not None and signal.getsignal(signum) is not handler:
                signal.signal(signum, handler)
    raise_if_signalled()
    return started


def raise_if_signalled() -> None:
    """Raise (``KeyboardInterrupt`` / :class:`Terminated`) for the first SIGINT/SIGTERM the command
    took, if any: one whose exception was lost on its way (the module docstring). What a step
    that cannot be undone calls first; outside a command it does nothing."""
    if _received:
        raise interruption(_received[0])


def new_item() -> None:
    """The command begins its next item (a config): a signal from here on is about that item's results."""
    del _complete[:]


def results_complete(folder: Path) -> None:
    """``folder``'s results were just swapped in whole: a signal from now on (until the next item)
    ends the command naming it complete."""
    _complete[:] = [Path(folder)]


def signal_line(signum: int) -> str:
    """The ``error:`` text of a command ended by ``signum`` (SIGINT or SIGTERM)."""
    what = "interrupted (SIGINT)" if signum == signal.SIGINT else "terminated (SIGTERM)"
    if _complete:
        return f"{what} after the results were written: {_complete[-1]} is complete"
    return f"{what}; no results half-written"
