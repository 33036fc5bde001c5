"""Bad-input harness: run a CLI with a bad input or fault, check how it fails.

Helpers, not tests. A case runs a command (``python -m sim ...``, ``python -m federated
...``) in a subprocess, optionally with a file-size limit (a full disk), with folders
read-only (a read-only bind mount in a private mount namespace when the tests run as
root, where permissions do not apply; ``chmod`` otherwise), or with a signal sent once
its output shows it is working; or calls a CLI's ``main(argv)`` in-process (cheap,
for pure validation). :func:`check_failure` then asserts the exit code, that stderr names
the given substrings, that there is no traceback, and that a snapshot of the earlier
results is unchanged.
"""
from __future__ import annotations

import contextlib
import ctypes
import hashlib
import io
import os
import resource
import signal as signals
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping

REPO = Path(__file__).resolve().parents[1]
READ_ONLY_REASON = "Read-only file system" if os.getuid() == 0 else "Permission denied"


@dataclass(frozen=True)
class Outcome:
    """What a run did: exit code, stdout and stderr text."""

    code: int
    stdout: str
    stderr: str


def snapshot(folder: Path) -> dict[str, tuple[str, int]]:
    """(sha256, mtime_ns) of every file under ``folder`` by relative path; hidden leftovers included."""
    folder = Path(folder)
    out = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            out[str(path.relative_to(folder))] = (hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns)
        elif path.is_dir():
            out[str(path.relative_to(folder)) + "/"] = ("dir", 0)
    return out


def _mount_read_only(folders: list[Path]) -> None:
    """In a forked child (root): a private mount namespace where each folder is a read-only bind mount."""
    libc = ctypes.CDLL(None, use_errno=True)
    ms_rdonly, ms_remount, ms_bind, ms_rec, ms_private, clone_newns = 1, 32, 4096, 16384, 1 << 18, 0x00020000

    def check(rc: int, what: str) -> None:
        if rc != 0:
            raise OSError(ctypes.get_errno(), f"{what} failed")
    check(libc.unshare(clone_newns), "unshare")
    check(libc.mount(None, b"/", None, ms_rec | ms_private, None), "mount --make-rprivate /")
    for folder in folders:
        path = os.fsencode(folder)
        check(libc.mount(path, path, None, ms_bind, None), "bind mount")
        check(libc.mount(None, path, None, ms_remount | ms_bind | ms_rdonly, None), "read-only remount")


def _preexec(file_size: int | None, read_only: list[Path]) -> Callable[[], None] | None:
    if file_size is None and not read_only:
        return None

    def setup() -> None:
        if read_only and os.getuid() == 0:
            _mount_read_only(read_only)
        if file_size is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (file_size, file_size))
    return setup


@contextlib.contextmanager
def _chmod_read_only(folders: list[Path]):
    """Without root, permissions make a folder read-only (restored afterwards)."""
    if os.getuid() == 0 or not folders:
        yield
        return
    modes = {f: f.stat().st_mode for f in folders}
    try:
        for f in folders:
            os.chmod(f, 0o555)
        yield
    finally:
        for f, mode in modes.items():
            os.chmod(f, mode)


def run_cli(args: Iterable[str], *, env: Mapping[str, str] | None = None, cwd: Path = REPO,
            file_size: int | None = None, read_only: Iterable[Path] = (), signal: int | None = None,
            signal_after: str = "", signal_delay: float = 0.3, timeout: float = 120.0) -> Outcome:
    """Run ``python <args>`` in a subprocess; ``env`` entries are added to this process's environment.

    ``file_size``: RLIMIT_FSIZE in bytes (a full disk, as ``ulimit -f``). ``read_only``:
    folders the process cannot write to (stderr then says :data:`READ_ONLY_REASON`). ``signal``: sent ``signal_delay`` s after stderr first contains ``signal_after``.
    """
    full_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    full_env = {k: v for k, v in full_env.items() if v is not None}
    cmd = [sys.executable, *map(str, args)]
    read_only = [Path(f) for f in read_only]
    with _chmod_read_only(read_only):
        return _run(cmd, cwd, full_env, _preexec(file_size, read_only), signal, signal_after, signal_delay, timeout)


@contextlib.contextmanager
def _sigint_as_in_a_terminal():
    """Children started inside the block get SIGINT's default action, as a terminal gives it. A shell's
    background job (``make test &`` in a script) runs with SIGINT ignored, which every child would
    inherit and Python then keep (no KeyboardInterrupt); a handler set here resets to the default on exec."""
    if signals.getsignal(signals.SIGINT) is not signals.SIG_IGN:
        yield
        return
    signals.signal(signals.SIGINT, signals.default_int_handler)
    try:
        yield
    finally:
        signals.signal(signals.SIGINT, signals.SIG_IGN)


def _run(cmd, cwd, env, preexec, signal, signal_after, signal_delay, timeout) -> Outcome:
    with _sigint_as_in_a_terminal():
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                preexec_fn=preexec)
    if signal is None:
        out, err = proc.communicate(timeout=timeout)
        return Outcome(proc.returncode, out.decode(errors="replace"), err.decode(errors="replace"))
    seen = b""
    deadline = time.monotonic() + timeout
    os.set_blocking(proc.stderr.fileno(), False)
    while signal_after.encode() not in seen and proc.poll() is None and time.monotonic() < deadline:
        chunk = proc.stderr.read() or b""
        seen += chunk
        if not chunk:
            time.sleep(0.02)
    time.sleep(signal_delay)
    if proc.poll() is None:
        proc.send_signal(signal)
    os.set_blocking(proc.stderr.fileno(), True)
    out, err = proc.communicate(timeout=timeout)
    return Outcome(proc.returncode, out.decode(errors="replace"), (seen + err).decode(errors="replace"))


def run_inprocess(main: Callable[[list[str]], int], argv: list[str]) -> Outcome:
    """Call a CLI's ``main(argv)`` here, capturing stdout/stderr; an escaping exception becomes its traceback in stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        except BaseException:  # the harness must see it: a bad input may not escape as an exception
            traceback.print_exc(file=err)
            code = -1
    return Outcome(int(code), out.getvalue(), err.getvalue())


def error_lines(stderr: str) -> list[str]:
    """The ``error:`` lines of stderr (progress bars redraw with carriage returns)."""
    lines = stderr.replace("\r", "\n").splitlines()
    return [line.strip() for line in lines if line.strip().startswith("error:")]


def run_pipeline(config: Path, commands: Iterable[str], env: Mapping[str, str], timeout: float = 300.0) -> Outcome:
    """Run each command (``"sim generate"``, ``"federated train"``, ...) on ``config`` in turn, in a
    subprocess with ``env``; asserts every one exits 0; returns the last one's outcome."""
    done = None
    for command in commands:
        done = run_cli(["-m", *command.split(), config], env=env, timeout=timeout)
        assert done.code == 0, f"{command}: exit {done.code}\n{done.stderr[-3000:]}"
    return done


def check_failure(outcome: Outcome, code: int, names: Iterable[str] = (), *,
                  before: Mapping[str, tuple[str, int]] | None = None, results: Path | None = None) -> None:
    """Assert exit ``code``, one ``error:`` line naming every string of ``names``, no traceback,
    and (given ``before`` and ``results``) the results folder as it was."""
    detail = f"exit {outcome.code}, stderr:\n{outcome.stderr[-3000:]}"
    assert "Traceback" not in outcome.stderr, detail
    assert outcome.code == code, detail
    errors = error_lines(outcome.stderr)
    assert len(errors) == 1, detail
    for name in names:
        assert str(name) in errors[0], f"{name!r} not named in: {errors[0]}"
    if before is not None:
        assert results is not None
        assert snapshot(results) == before, "earlier results changed"

