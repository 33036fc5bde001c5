"""What every command line of the project shares: one ``error:`` line, exit codes, signals.

Exit status: 0 done, 2 bad input, 1 a failure (simulation, or results that cannot be
written: :class:`sim.base.atomic.WriteError`), 130 interrupted (SIGINT), 143 terminated
(SIGTERM). :func:`run_main` maps the two signals to one line each; SIGTERM is raised as
:class:`Terminated` in the main thread, so cleanup (staging folders) runs as for SIGINT.
"""
from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable

from tqdm import tqdm


def fail(message: str, code: int) -> int:
    """Print ``error: message`` (one line, above any progress bar) and return ``code``."""
    tqdm.write(f"error: {message}", file=sys.stderr)
    return code


class Terminated(BaseException):
    """SIGTERM, raised in the main thread."""


def _on_sigterm(signum, frame) -> None:
    raise Terminated()


def run_main(body: Callable[[], int]) -> int:
    """``body()``, with SIGINT → one line, exit 130, and SIGTERM → one line, exit 143."""
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if in_main_thread else None
    try:
        return body()
    except KeyboardInterrupt:
        return fail("interrupted (SIGINT); no results half-written", 130)
    except Terminated:
        return fail("terminated (SIGTERM); no results half-written", 143)
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)
