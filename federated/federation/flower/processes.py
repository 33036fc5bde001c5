"""The OS processes of a Flower federation: start them, wait for them, stop every one.

Flower's daemons do not stay in the process group they were started in:
``flower-superlink`` and ``flower-supernode`` each spawn a ``flower-superexec`` in a new
session, which spawns ``flwr-serverapp``/``flwr-clientapp``/``flwr-simulation`` (and Ray
its raylet and workers). Killing a process group therefore misses grandchildren, and
``flwr run`` leaves its SuperLink running on purpose. :class:`ProcessSet` starts each
process in a session of its own and marks it with an environment variable
(``DRIVEFED_FLOWER_TAG=<unique id>``) that every descendant inherits, whatever session
it moves to (plus any further marker the caller names, e.g. a per-run ``FLWR_HOME``);
:meth:`ProcessSet.stop` signals the groups, then every live process that carries a
marker (found in ``/proc/<pid>/environ``), SIGTERM first, SIGKILL after a grace period.
A ``with`` block stops everything on exit, also on an exception.

Linux-only by the ``/proc`` scan (the testbed's platform); elsewhere :meth:`stop` still
stops the process groups it started.
"""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

TAG_ENV = "DRIVEFED_FLOWER_TAG"
PROC = Path("/proc")


class ProcessError(RuntimeError):
    """A managed process failed to start, exited early, or did not become ready in time."""


def free_ports(count: int, host: str = "127.0.0.1") -> list[int]:
    """``count`` distinct TCP ports that were free on ``host`` a moment ago.

    All sockets are held open until every port is picked, so the ports are distinct; a
    port can still be taken by someone else before the caller binds it (callers retry).
    """
    socks: list[socket.socket] = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((host, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _state_and_environ(pid: int) -> tuple[str, bytes] | None:
    try:
        stat = (PROC / str(pid) / "stat").read_text()
        environ = (PROC / str(pid) / "environ").read_bytes()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    # /proc/<pid>/stat: "pid (comm) state ..."; comm may hold spaces and parentheses.
    state = stat[stat.rfind(")") + 2 :].split(" ", 1)[0]
    return state, environ


def tagged_pids(tag: str) -> list[int]:
    """PIDs of live (non-zombie) processes whose environment carries ``DRIVEFED_FLOWER_TAG=tag``."""
    return pids_with_env(f"{TAG_ENV}={tag}")


def pids_with_env(entry: str) -> list[int]:
    """PIDs of live (non-zombie) processes whose environment holds ``entry`` (``KEY=value``)."""
    marker = entry.encode()
    found = []
    if not PROC.is_dir():
        return found
    for entry in PROC.iterdir():
        if not entry.name.isdigit():
            continue
        info = _state_and_environ(int(entry.name))
        if info is None:
            continue
        state, environ = info
        if state not in ("Z", "X") and marker in environ.split(b"\0"):
            found.append(int(entry.name))
    return sorted(found)


def _signal(pids: Sequence[int], sig: int) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, sig)


@dataclass
class Managed:
    """One started process: its name, the Popen handle and the file its output goes to."""

    name: str
    popen: subprocess.Popen
    log_path: Path

    def log_tail(self, lines: int = 30) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


class ProcessSet:
    """Processes started for one federation, each in its own session, all tagged.

    ``log_dir`` receives ``<name>.log`` (stdout and stderr) per process; ``env`` is the
    environment they start with (default: ours), plus the tag.
    """

    def __init__(self, log_dir: Path, env: Mapping[str, str] | None = None, tag: str | None = None,
                 also_marked_by: Sequence[str] = ()):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.tag = tag or uuid.uuid4().hex
        self.env = {**(os.environ if env is None else env), TAG_ENV: self.tag}
        # Further ``KEY=value`` entries of ``env`` that only our descendants carry (e.g. a
        # per-run FLWR_HOME): seen here, Ray's agents lost the tag but kept FLWR_HOME.
        self.markers = [f"{TAG_ENV}={self.tag}", *also_marked_by]
        self.procs: list[Managed] = []

    def start(self, name: str, argv: Sequence[str], cwd: Path | None = None) -> Managed:
        """Start ``argv`` in a new session with the tagged environment; output to ``<name>.log``."""
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "ab") as log_file:
            try:
                popen = subprocess.Popen(
                    list(argv),
                    stdin=subprocess.DEVNULL,
                    stdout=log_file,
                    stderr=subprocess.STDOUT,
                    env=self.env,
                    cwd=cwd,
                    start_new_session=True,
                )
            except OSError as exc:
                raise ProcessError(f"cannot start {name} ({argv[0]}): {exc}") from exc
        proc = Managed(name, popen, log_path)
        self.procs.append(proc)
        return proc

    def check_alive(self, proc: Managed) -> None:
        """Raise :class:`ProcessError` with the log tail if ``proc`` has exited."""
        code = proc.popen.poll()
        if code is not None:
            raise ProcessError(f"{proc.name} exited with code {code}; last lines of {proc.log_path}:\n{proc.log_tail()}")

    def wait_http_ok(self, proc: Managed, url: str, timeout: float) -> None:
        """Poll ``url`` until it answers 2xx; :class:`ProcessError` if ``proc`` dies or time runs out."""
        deadline = time.monotonic() + timeout
        while True:
            self.check_alive(proc)
            with contextlib.suppress(urllib.error.URLError, OSError):
                with urllib.request.urlopen(url, timeout=0.5) as response:  # noqa: S310 (loopback URL we built)
                    if 200 <= response.status < 300:
                        return
            if time.monotonic() > deadline:
                raise ProcessError(
                    f"{proc.name} not ready at {url} after {timeout:g} s; last lines of {proc.log_path}:\n{proc.log_tail()}"
                )
            time.sleep(0.2)

    def wait_log(self, proc: Managed, text: str, timeout: float, watch: Sequence[Managed] = ()) -> None:
        """Wait until ``text`` appears in ``proc``'s log; :class:`ProcessError` on timeout, or at once
        when ``proc`` or one of ``watch`` (what it needs, e.g. its SuperLink) exits."""
        deadline = time.monotonic() + timeout
        while True:
            # The log first: a process that wrote ``text`` and then exited did write it.
            with contextlib.suppress(FileNotFoundError):
                if text in proc.log_path.read_text(errors="replace"):
                    return
            for needed in (proc, *watch):
                self.check_alive(needed)
            if time.monotonic() > deadline:
                raise ProcessError(f"{proc.name}: {text!r} not in its log after {timeout:g} s:\n{proc.log_tail()}")
            time.sleep(0.2)

    def stop_one(self, proc: Managed, grace: float = 5.0) -> None:
        """Stop one process and its session (SIGTERM, then SIGKILL after ``grace`` s)."""
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.popen.pid, signal.SIGTERM)
        try:
            proc.popen.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.popen.pid, signal.SIGKILL)
            proc.popen.wait(timeout=grace)

    def marked(self) -> list[int]:
        """Live PIDs whose environment holds the tag or another of :attr:`markers`."""
        return sorted({pid for marker in self.markers for pid in pids_with_env(marker)})

    def alive(self) -> list[int]:
        """PIDs still running that we started or that descend from them (by the markers)."""
        ours = {p.popen.pid for p in self.procs if p.popen.poll() is None}
        return sorted(ours | set(self.marked()))

    def stop(self, grace: float = 5.0) -> None:
        """Stop every process of the set and every descendant that carries the tag.

        SIGTERM to each started session and to every tagged process (the daemons shut
        their children down on SIGTERM), wait up to ``grace`` s; then SIGKILL whatever
        carries the tag, repeatedly for up to ``grace`` s (a dying daemon can still spawn
        a child after a sweep), and reap our own children.
        """
        for proc in self.procs:
            if proc.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.popen.pid, signal.SIGTERM)
        _signal(self.marked(), signal.SIGTERM)
        deadline = time.monotonic() + grace
        while self.alive() and time.monotonic() < deadline:
            time.sleep(0.1)
        deadline = time.monotonic() + grace
        while True:
            leftover = self.alive()
            if not leftover or time.monotonic() > deadline:
                break
            for proc in self.procs:
                if proc.popen.poll() is None:
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(proc.popen.pid, signal.SIGKILL)
            _signal(leftover, signal.SIGKILL)
            time.sleep(0.1)
        for proc in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.popen.wait(timeout=grace)

    def __enter__(self) -> "ProcessSet":
        return self

    def __exit__(self, *exc_info) -> None:
        self.stop()
