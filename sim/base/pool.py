"""A pool of forked worker processes, each on its own pipe: what the dataset sweep and the
per-experiment train / replay run on many cores.

Fork, not spawn: a worker starts in milliseconds with the parent's imports. The parent must not
have started threads that a child needs (a libsumo simulation, torch's thread pool); OpenBLAS
re-creates its threads after a fork.

Signals: a worker ignores SIGINT (Ctrl-C reaches the parent, which decides) and ends on
SIGTERM as the parent's command would (its staging folders removed, no traceback), exiting
143. A SIGTERM sent to the whole process group (a supervisor, ``kill -- -PGID``) thus ends
the run once, from the parent, with the command's one line: the parent takes a worker that
ended so as a SIGTERM to itself. When the parent leaves early (a signal, an exception) it
sends its busy workers SIGTERM, so none of them swaps results in after it has gone.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import time
from multiprocessing.connection import wait
from typing import Callable, Sequence

from sim.base.signals import SIGNAL_STATUS, Terminated

STOP_GRACE = 5.0  # s the workers have, together, to end once the parent leaves; then they are killed


def _worker(conn, task: Callable) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; Ctrl-C reaches it
    try:
        while True:
            msg = conn.recv()
            if msg is None:
                return
            key, item = msg
            try:
                result = ("ok", task(item))
            except Exception as exc:  # reported to the parent, which names the item
                result = ("error", f"{type(exc).__name__}: {exc}")
            conn.send((key, *result))
    except Terminated:  # SIGTERM (from the parent leaving, or to the whole group): the parent says the line
        sys.exit(SIGNAL_STATUS[signal.SIGTERM])


def _signalled(code: int | None) -> bool:
    """Whether a worker's exit status says SIGTERM ended it (by its handler, or killed by the signal)."""
    return code in (SIGNAL_STATUS[signal.SIGTERM], -signal.SIGTERM)


def worker_pool(items: Sequence, jobs: int, on_done: Callable[[object, str, object], None], task: Callable) -> None:
    """Run ``task(item)`` for every item on ``jobs`` forked worker processes, in order, a worker
    taking the next item when it is free; ``on_done(item, "ok", value)`` or ``on_done(item,
    "error", why)`` in the parent as each finishes (``why``: the exception, or how the worker died).

    Each worker has its own pipe, so one that dies (killed, a native crash) is seen at once: its
    item fails, a fresh worker takes the rest; one that SIGTERM ended raises :class:`Terminated`
    here (the module docstring). Workers ignore SIGINT (the parent decides); when the parent
    leaves early (an exception such as Ctrl-C) it sends the busy ones SIGTERM; it then waits
    up to :data:`STOP_GRACE` s for them all, and kills what is left. Items and values cross a
    pipe (they pickle); the task is inherited by the fork.
    """
    ctx = mp.get_context("fork")
    todo = list(range(len(items)))
    workers: dict = {}  # conn -> [process, item key or None]

    def spawn() -> None:
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_worker, args=(child, task), daemon=True)
        proc.start()
        child.close()
        workers[parent] = [proc, None]

    def feed(conn) -> None:
        key = todo.pop(0) if todo else None
        workers[conn][1] = key
        try:
            conn.send(None if key is None else (key, items[key]))
        except OSError:  # the worker died after its last reply: the item goes to a fresh one
            proc = workers.pop(conn)[0]
            proc.join()
            conn.close()
            if key is not None:
                todo.insert(0, key)
                spawn()
                feed(list(workers)[-1])

    for _ in range(min(jobs, len(items))):
        spawn()
    for conn in list(workers):
        feed(conn)
    try:
        while any(w[1] is not None for w in workers.values()):
            busy = {c: w for c, w in workers.items() if w[1] is not None}
            ready = wait(list(busy) + [w[0].sentinel for w in busy.values()])
            for conn, (proc, key) in busy.items():
                if conn in ready:
                    try:
                        got, status, value = conn.recv()
                    except (EOFError, OSError):
                        pass  # died: handled below through its sentinel
                    else:
                        on_done(items[got], status, value)
                        feed(conn)
                        continue
                if proc.sentinel in ready or not proc.is_alive():
                    proc.join()
                    code = proc.exitcode
                    if _signalled(code):
                        raise Terminated()
                    why = (f"worker pid {proc.pid} killed by signal {-code}" if code is not None and code < 0
                           else f"worker pid {proc.pid} exited with status {code}")
                    on_done(items[key], "error", why)
                    del workers[conn]
                    conn.close()
                    if todo:
                        spawn()
                        feed(list(workers)[-1])
    except BaseException:
        for proc, key in workers.values():
            if key is not None and proc.is_alive():  # busy: its item must not be swapped in now
                try:
                    os.kill(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        raise
    finally:
        deadline = time.monotonic() + STOP_GRACE
        for conn, (proc, key) in workers.items():
            try:
                if key is not None:
                    conn.send(None)
            except OSError:
                pass
            proc.join(timeout=max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join()
