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
from collections.abc import Callable, Sequence
from pathlib import Path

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
