"""Flower's own programs, started and driven the documented way (Flower 1.42).

- :func:`start_superlink`: ``flower-superlink`` (the coordinator; ``simulation=True``
  runs ClientApps on Flower's Ray simulation engine instead of waiting for SuperNodes).
- :func:`start_supernode`: one ``flower-supernode`` per vehicle, its vehicle (and where
  its data lives) in ``--node-config``.
- :func:`submit_run` / :func:`stream_logs` / :func:`run_status`: ``flwr run``, ``flwr
  log`` and ``flwr ls`` against a named SuperLink connection in ``$FLWR_HOME/config.toml``.

Every program gets :func:`flower_environment`: its own ``FLWR_HOME`` (the Flower config
file and installed app bundles stay out of the user's ``~/.flwr``), telemetry and update
checks off, and no per-run dependency installation (``flwr run`` would otherwise build an
environment with uv, which ignores pip's local CPU torch). The executables are taken from
the running interpreter's environment, so the venv needs no activation.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from sim.base.atomic import write_atomic as _write_atomic

from federated.federation.flower.processes import Managed, ProcessError, ProcessSet
from federated.federation.strategy import FederationError

APP_DIR = Path(__file__).resolve().parent / "app"
"""The Flower App (its ``pyproject.toml``) that ``flwr run`` bundles and submits."""

FLOWER_HINT = "install the Flower extra: .venv/bin/pip install -e '.[flower]'"
# Caps, not expected durations: each wait polls for its condition and fails at once when the
# process it waits on exits. Idle, a program is ready or a CLI call answers in seconds; on a
# busy 2-core machine (load 5 and more) each takes ten times that, so the caps are minutes.
CLI_TIMEOUT = 600.0  # s, for one short flwr CLI call (submit, status, register)
READY_TIMEOUT = 300.0  # s, for a SuperLink to answer, a SuperNode to start or connect
SUPERLINK = "superlink"  # the name (and log file) of the SuperLink process a deployment starts


class FlowerError(FederationError):
    """Flower is missing, a Flower program failed, or a run did not finish well.

    A :class:`FederationError`, so the pipeline reports it as a failed training (one
    message, exit code 1) like a round without enough replies.
    """


@dataclass(frozen=True)
class TLSFiles:
    """PEM files for a TLS SuperLink: CA certificate, server certificate and key."""

    ca_cert: Path
    server_cert: Path
    server_key: Path


def flower_executable(name: str) -> str:
    """Absolute path of a Flower program (``flwr``, ``flower-superlink``, ...)."""
    beside = Path(sys.executable).parent / name
    if beside.exists():
        return str(beside)
    found = shutil.which(name)
    if found is None:
        raise FlowerError(f"{name} not found beside {sys.executable} nor on PATH; {FLOWER_HINT}")
    return found


def flower_environment(home: Path, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for Flower programs with ``FLWR_HOME=home`` (see the module docstring).

    The interpreter's bin directory goes first on PATH: the SuperLink and SuperNode start
    ``flower-superexec`` and the app processes by name.
    """
    env = dict(os.environ if base is None else base)
    bin_dir = str(Path(sys.executable).parent)
    env.update(
        FLWR_HOME=str(home),
        FLWR_TELEMETRY_ENABLED="0",
        FLWR_DISABLE_UPDATE_CHECK="1",
        FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION="1",
        RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO="0",
        PATH=bin_dir + os.pathsep + env.get("PATH", ""),
    )
    return env


def toml_value(value: str | int | float | bool) -> str:
    """``value`` as a TOML literal for Flower's ``key=value`` config strings."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if not isinstance(value, str):
        raise TypeError(f"config values must be str, int, float or bool, got {type(value).__name__}")
    if '"' in value or "\n" in value:
        # Flower splits "k=v k=v" with a regex that cannot escape quotes.
        raise ValueError(f"config value {value!r} must not contain double quotes or newlines")
    return f'"{value}"'


def config_arg(values: Mapping[str, str | int | float | bool]) -> str:
    """``--node-config``/``--federation-config`` string: ``key="value" key=3 ...``."""
    for key in values:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", key):
            raise ValueError(f"config key {key!r} must be letters, digits, '-', '_' or '.'")
    return " ".join(f"{k}={toml_value(v)}" for k, v in values.items())


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and ``os.replace`` (sim's writer)."""
    _write_atomic(Path(path), text)


def write_connection(
    home: Path, name: str, address: str, *, insecure: bool = True, root_certificates: Path | None = None
) -> None:
    """Make ``$FLWR_HOME/config.toml`` name one SuperLink connection (the default).

    ``address`` is the SuperLink's ``host:port``. With TLS, ``root_certificates`` is the
    CA certificate the ``flwr`` CLI verifies the SuperLink with.
    """
    lines = ["[superlink]", f"default = {toml_value(name)}", "", f"[superlink.{name}]", f"address = {toml_value(address)}"]
    if insecure:
        lines.append("insecure = true")
    elif root_certificates is not None:
        lines.append(f"root-certificates = {toml_value(str(root_certificates))}")
    write_atomic(Path(home) / "config.toml", "\n".join(lines) + "\n")


def start_superlink(
    procs: ProcessSet,
    *,
    port: int,
    host: str = "127.0.0.1",
    simulation: bool = False,
    tls: TLSFiles | None = None,
    enable_supernode_auth: bool = False,
    ready_timeout: float = READY_TIMEOUT,
    name: str = SUPERLINK,
) -> Managed:
    """Start ``flower-superlink`` on ``host:port`` (one HTTP port for the Fleet, Control
    and Runtime APIs in 1.42) and wait until its health endpoint answers."""
    argv = [flower_executable("flower-superlink"), "--host", host, "--port", str(port)]
    argv += ["--disable-runtime-dependency-installation"]
    if simulation:
        argv.append("--simulation")
    if tls is None:
        argv.append("--insecure")
    else:
        argv += ["--ssl-ca-certfile", str(tls.ca_cert), "--ssl-certfile", str(tls.server_cert)]
        argv += ["--ssl-keyfile", str(tls.server_key)]
    if enable_supernode_auth:
        argv.append("--enable-supernode-auth")
    proc = procs.start(name, argv)
    if tls is None:
        procs.wait_http_ok(proc, f"http://{host}:{port}/health", ready_timeout)
    else:
        procs.wait_log(proc, "Uvicorn running on", ready_timeout)
    return proc


def start_supernode(
    procs: ProcessSet,
    *,
    name: str,
    superlink: str,
    port: int,
    node_config: Mapping[str, str | int | float | bool],
    host: str = "127.0.0.1",
    root_certificates: Path | None = None,
    auth_private_key: Path | None = None,
    max_retries: int | None = None,
    ready_timeout: float = READY_TIMEOUT,
) -> Managed:
    """Start one ``flower-supernode`` connecting to ``superlink`` (``host:port``); return once
    its Runtime API listens (:func:`wait_connected`: once it has connected).

    ``port`` is the node's own local Runtime API port (distinct per node on a machine);
    ``node_config`` tells the ClientApp which vehicle this node is. ``max_retries``: give
    up connecting after that many retries (Flower's default: retry forever).
    """
    argv = [flower_executable("flower-supernode"), "--superlink", superlink]
    argv += ["--host", host, "--port", str(port), "--node-config", config_arg(node_config)]
    if root_certificates is None:
        argv.append("--insecure")
    else:
        argv += ["--root-certificates", str(root_certificates)]
    if auth_private_key is not None:
        argv += ["--auth-supernode-private-key", str(auth_private_key)]
    if max_retries is not None:
        argv += ["--max-retries", str(max_retries)]
    proc = procs.start(name, argv)
    # Its Runtime HTTP API bound ``port`` (a port taken meanwhile: it exits, ProcessError, and
    # :func:`~federated.federation.flower.federations.with_free_ports` retries with others).
    procs.wait_log(proc, "Uvicorn running on", ready_timeout, watch=_superlinks(procs))
    return proc


def wait_connected(procs: ProcessSet, nodes: Sequence[Managed], timeout: float = READY_TIMEOUT) -> None:
    """Wait until every SuperNode of ``nodes`` has connected to the SuperLink (its ``SuperNode ID``
    logged), so that a run submitted next finds them all and its connect deadline waits only for
    vehicles that do not come. :class:`ProcessError` at once if a node or the set's SuperLink exits."""
    for node in nodes:
        procs.wait_log(node, "SuperNode ID:", timeout, watch=_superlinks(procs))


def _superlinks(procs: ProcessSet) -> list[Managed]:
    return [p for p in procs.procs if p.name == SUPERLINK]


def flwr_cli(env: Mapping[str, str], args: Sequence[str], what: str) -> str:
    try:
        done = subprocess.run(
            [flower_executable("flwr"), *args],
            env=dict(env),
            capture_output=True,
            text=True,
            timeout=CLI_TIMEOUT,
            stdin=subprocess.DEVNULL,
        )
    except subprocess.TimeoutExpired as exc:
        raise FlowerError(f"{what}: `flwr {' '.join(args)}` did not answer within {CLI_TIMEOUT:g} s") from exc
    if done.returncode != 0:
        raise FlowerError(f"{what}: `flwr {' '.join(args)}` failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")
    return done.stdout


def json_output(text: str, what: str) -> dict:
    start = text.find("{")
    try:
        return json.loads(text[start:])
    except (ValueError, TypeError) as exc:
        raise FlowerError(f"{what}: unexpected output from flwr:\n{text}") from exc


def submit_run(
    env: Mapping[str, str],
    connection: str,
    run_config: Path,
    federation_config: Mapping[str, str | int | float | bool] | None = None,
    app_dir: Path = APP_DIR,
) -> int:
    """``flwr run APP CONNECTION --run-config FILE.toml``; returns the run id.

    ``federation_config`` (simulation only) sets e.g. ``num-supernodes`` for this run.
    """
    args = ["run", str(app_dir), connection, "--run-config", str(run_config), "--format", "json"]
    if federation_config:
        args += ["--federation-config", config_arg(federation_config)]
    out = json_output(flwr_cli(env, args, "submitting the Flower run"), "submitting the Flower run")
    if not out.get("success") or out.get("run-id") is None:
        raise FlowerError(f"submitting the Flower run failed: {out}")
    return int(out["run-id"])


def stream_logs(procs: ProcessSet, connection: str, run_id: int, name: str = "run") -> Managed:
    """``flwr log RUN_ID CONNECTION --stream`` into ``<name>.log``; it exits when the run ends."""
    return procs.start(name, [flower_executable("flwr"), "log", str(run_id), connection, "--stream"])


def run_status(env: Mapping[str, str], connection: str, run_id: int) -> tuple[str, str]:
    """(status, details) of a run, e.g. ``("finished:completed", "N/A")``."""
    out = json_output(flwr_cli(env, ["ls", connection, "--run-id", str(run_id), "--format", "json"], "run status"), "run status")
    runs = out.get("runs") or []
    if not runs:
        raise FlowerError(f"run {run_id} unknown to SuperLink connection {connection!r}: {out}")
    return str(runs[0].get("status", "")), str(runs[0].get("status-details", ""))


def stop_run(env: Mapping[str, str], connection: str, run_id: int) -> None:
    """``flwr stop RUN_ID CONNECTION`` (best effort: the run may have ended already)."""
    try:
        flwr_cli(env, ["stop", str(run_id), connection], "stopping the run")
    except FlowerError:
        pass


__all__ = [
    "APP_DIR",
    "CLI_TIMEOUT",
    "READY_TIMEOUT",
    "SUPERLINK",
    "FlowerError",
    "ProcessError",
    "TLSFiles",
    "config_arg",
    "flower_environment",
    "flower_executable",
    "run_status",
    "start_superlink",
    "start_supernode",
    "stop_run",
    "stream_logs",
    "submit_run",
    "toml_value",
    "wait_connected",
    "write_atomic",
    "write_connection",
]
