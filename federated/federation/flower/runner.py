"""The Flower runner: Algorithm 1 on Flower, called like :func:`federated.federation.inprocess.run_inprocess`.

:func:`run_flower` takes the pipeline's clients and strategy and returns the same
:class:`FederationResult` (θ̂_S and the round records), extended to a :class:`FlowerResult`
with θ̂ after every round, each vehicle's θ_personal (computed on its node), the vehicles
absent from the run, the audit of every message and timings. The clients are not shipped
anywhere: each Flower node builds its own from the experiment config and its own data
(:mod:`federated.federation.flower.client_app`);
the coordinator passes their order (the aggregation order), θ₀, the strategy's bounds
and ``min_replies``, and a fingerprint of every client's settings and data size, which the
ServerApp checks each node against before round 1, and the quorum ``min_vehicles``: with
fewer than all but at least that many vehicles identified at the connect deadline the run
goes on with the present ones and the others are ``absent`` (default: every vehicle).

How a run goes (everything it starts is stopped when it returns or fails):

1. a work folder (``work_dir`` or a temporary one): its own ``FLWR_HOME``, the run
   config, the ServerApp's result and progress files, one log per process;
2. the federation starts (:mod:`federated.federation.flower.federations`; default: the simulation
   engine), ``flwr run`` submits the app, ``flwr log --stream`` records the run's log;
3. a progress bar follows the rounds; the whole run has a deadline (start-up, connect,
   identification, one ``round_timeout`` per round and for personalization), and fails at
   once if the SuperLink it started exits;
4. the result file is read; a failed round (too few replies) raises
   :class:`FederationError` as in-process, any other failure :class:`FlowerError` with
   the ServerApp's message and the log's last lines.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from sim.base.progress import progress_bar
from federated.federation.client import VehicleClient
from federated.federation.flower.client_app import client_fingerprint
from federated.federation.flower.federations import ExistingSuperLink, Simulation
from federated.federation.flower.launch import (APP_DIR, SUPERLINK, FlowerError, flower_environment, run_status, stop_run,
                                                stream_logs, submit_run)
from federated.federation.flower.processes import ProcessError, ProcessSet
from federated.federation.flower.run_config import RunSpec
from federated.federation.inprocess import FederationResult, RoundRecord
from federated.federation.privacy import DPFedAvg
from federated.federation.strategies.fedavg import FedAvg
from federated.federation.strategy import FederationError

DEFAULT_ROUND_TIMEOUT = 600.0  # s: a distributed round always has a deadline
STARTUP_BUDGET = 600.0  # s: SuperLink, Ray and app start-up on a loaded 2-core machine (a cap: seconds idle)
LOG_GRACE = 120.0  # s for the log stream to end once the result is in (it ends with the run; a cap)

log = logging.getLogger("federated.federation.flower")


@dataclass
class FlowerResult(FederationResult):
    """:class:`FederationResult` plus what the Flower run also produced."""

    round_params: list[dict[str, np.ndarray]] = field(default_factory=list)
    personalized: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    personalize_failed: dict[str, str] = field(default_factory=dict)
    audit: list[dict] = field(default_factory=list)
    fleet: dict[str, int] = field(default_factory=dict)  # the present vehicles: {vehicle: node id}
    absent: list[str] = field(default_factory=list)  # configured vehicles that never took part
    seconds: dict[str, float] = field(default_factory=dict)
    work_dir: Path | None = None
    personal_method: str = ""  # whose personalization ``personalized`` holds


def _arrays(params: dict) -> dict[str, np.ndarray]:
    return {k: np.asarray(v, dtype=np.float64) for k, v in params.items()}


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _log_tail(procs: ProcessSet, lines: int = 40) -> str:
    parts = []
    for proc in procs.procs:
        tail = proc.log_tail(lines)
        if tail:
            parts.append(f"--- {proc.log_path.name}\n{tail}")
    return "\n".join(parts)


def result_from_record(record: dict, work_dir: Path | None) -> FlowerResult:
    """A :class:`FlowerResult` from the ServerApp's result JSON."""
    seconds = {k[len("seconds_"):]: float(v) for k, v in record.items() if k.startswith("seconds_")}
    return FlowerResult(
        params=_arrays(record["params"]),
        history=[RoundRecord(**r) for r in record["rounds"]],
        round_params=[_arrays(p) for p in record["round_params"]],
        personalized={v: _arrays(p) for v, p in record.get("personalized", {}).items()},
        personalize_failed=dict(record.get("personalize_failed", {})),
        audit=list(record.get("audit", [])),
        fleet=dict(record.get("fleet", {})),
        absent=list(record.get("absent", [])),
        seconds=seconds,
        work_dir=work_dir,
    )


def federation_from_environment():
    """The federation ``make train RUNNER=flower`` uses: :class:`ExistingSuperLink` if
    ``DRIVEFED_FLOWER_SUPERLINK=host:port`` is set (TLS CA certificate in
    ``DRIVEFED_FLOWER_ROOT_CERTIFICATES``, else insecure), otherwise :class:`Simulation`."""
    address = os.environ.get("DRIVEFED_FLOWER_SUPERLINK", "").strip()
    if not address:
        return Simulation()
    certificates = os.environ.get("DRIVEFED_FLOWER_ROOT_CERTIFICATES", "").strip()
    return ExistingSuperLink(address, Path(certificates) if certificates else None)


def run_flower(
    clients: Sequence[VehicleClient],
    initial_params: dict[str, np.ndarray],
    strategy: FedAvg,
    rounds: int,
    round_timeout: float | None = None,
    progress: bool = True,
    desc: str = "federation",
    setup=None,
    method: str = "federated",
    personalize: bool | str | None = True,
    *,
    federation=None,
    connect_timeout: float = 120.0,
    min_vehicles: int | None = None,
    poll_interval: float = 0.1,
    app_dir: Path = APP_DIR,
    work_dir: Path | None = None,
    keep_work_dir: bool = False,
) -> FlowerResult:
    """Algorithm 1 with ``clients``' vehicles on Flower; see the module docstring.

    ``setup`` (:class:`federated.config.TrainSetup`) names the experiment the nodes
    load; ``method`` the registry name of the method whose federation runs (its family makes the
    nodes' clients, its strategy the rounds). ``personalize``: the method whose personalization
    every node runs after the rounds (True: the setup's method that personalizes this federation, if
    any; False or None: none). ``round_timeout`` (s) bounds each round's wait for
    replies (None: :data:`DEFAULT_ROUND_TIMEOUT`). ``federation``: where the run goes
    (default :func:`federation_from_environment`). ``min_vehicles``: the quorum at the
    ``connect_timeout`` deadline (None: every vehicle). ``app_dir``: the Flower App to submit.
    The work folder is deleted afterwards unless ``work_dir`` is given or
    ``keep_work_dir`` is set (and kept, with its logs, when the run fails).
    """
    if setup is None:
        raise FlowerError("run_flower needs setup= (the experiment whose config and data the nodes load)")
    if not clients:
        raise FlowerError("run_flower needs at least one vehicle")
    check_quorum(min_vehicles, len(clients), strategy.min_replies)
    personal = personal_method(setup, method, personalize)
    spec = RunSpec(
        experiment=str(Path(setup.experiment.path).resolve()),
        method=method,
        vehicles=tuple(c.vehicle for c in clients),
        initial_params=_arrays(initial_params),
        bounds=dict(strategy.bounds),
        min_replies=strategy.min_replies,
        rounds=int(rounds),
        round_timeout=float(round_timeout or DEFAULT_ROUND_TIMEOUT),
        connect_timeout=float(connect_timeout),
        poll_interval=float(poll_interval),
        fingerprints={c.vehicle: client_fingerprint(c) for c in clients},
        personalize=bool(personal),
        personal_method=personal,
        result="",
        progress="",
        dp=strategy.mechanism.to_json() if isinstance(strategy, DPFedAvg) else "",
        min_vehicles=int(min_vehicles or 0),
    )
    result = run_spec(spec, federation or federation_from_environment(), app_dir=app_dir, work_dir=work_dir,
                      keep_work_dir=keep_work_dir, progress=progress, desc=desc)
    result.personal_method = personal
    return result


def personal_method(setup, method: str, personalize: bool | str | None) -> str:
    """The method whose personalization the nodes run ("" none): ``personalize`` itself when a name, with True the
    one trained method of ``setup`` that personalizes ``method``'s federation (or the registry's, for a setup
    that does not train it)."""
    if isinstance(personalize, str):
        return personalize
    if not personalize:
        return ""
    from federated import registry

    spec = setup.method(method)
    table = setup.table
    candidates = [m for m in setup.trained_methods if m in table and table[m].federation == spec.federation
                  and table[m].personalization != registry.NONE]
    if not candidates:
        candidates = [m for m, other in table.items() if other.federation == spec.federation
                      and other.personalization != registry.NONE]
    return candidates[0] if candidates else ""


def run_fleet(setup, method: str = "federated", federation=None, **options) -> FlowerResult:
    """Algorithm 1 + personalization for the experiment's whole fleet, from its config only.

    The coordinator needs no data: θ₀ and the bounds come from the model template, the
    fleet (in config order) and ``min_replies``/``min_vehicles``/``rounds``/``round_timeout``
    from the config; the nodes are not fingerprinted (the coordinator has no N_v to compare).
    ``options`` go to :func:`run_spec` (``work_dir``, ``progress``, ...) or override
    ``connect_timeout``/``round_timeout``/``min_vehicles``.
    """
    from federated.federation.builders import make_family, make_strategy

    spec_of = setup.method(method)
    template = make_family(setup, spec_of).template("", None, setup.experiment.step_length)
    strategy = make_strategy(template, setup.fed, len(setup.experiment.vehicles), spec_of)
    min_vehicles = options.pop("min_vehicles", setup.fed.min_vehicles)
    check_quorum(min_vehicles, len(setup.experiment.vehicles), strategy.min_replies)
    personal = personal_method(setup, method, True)
    spec = RunSpec(
        experiment=str(Path(setup.experiment.path).resolve()),
        method=method,
        vehicles=tuple(setup.experiment.vehicles),
        initial_params=template.get_shared(),
        bounds=dict(strategy.bounds),
        min_replies=strategy.min_replies,
        rounds=setup.fed.rounds,
        round_timeout=float(options.pop("round_timeout", None) or setup.fed.round_timeout or DEFAULT_ROUND_TIMEOUT),
        connect_timeout=float(options.pop("connect_timeout", 120.0)),
        poll_interval=0.1,
        fingerprints={},
        personalize=bool(personal),
        personal_method=personal,
        result="",
        progress="",
        dp=strategy.mechanism.to_json() if isinstance(strategy, DPFedAvg) else "",
        min_vehicles=int(min_vehicles or 0),
    )
    result = run_spec(spec, federation or federation_from_environment(), **options)
    result.personal_method = personal
    return result


def check_quorum(min_vehicles: int | None, vehicles: int, min_replies: int) -> None:
    """:class:`FlowerError` unless ``min_vehicles`` is None (every vehicle) or in
    [``min_replies``, ``vehicles``]: a smaller fleet could never aggregate a round."""
    if min_vehicles is None:
        return
    if isinstance(min_vehicles, bool) or not isinstance(min_vehicles, int) or not min_replies <= min_vehicles <= vehicles:
        raise FlowerError(f"min_vehicles must be an integer from min_replies = {min_replies} to the fleet's"
                          f" {vehicles} vehicles, got {min_vehicles!r}")


def run_spec(
    spec: RunSpec,
    federation,
    *,
    app_dir: Path = APP_DIR,
    work_dir: Path | None = None,
    keep_work_dir: bool = False,
    progress: bool = True,
    desc: str = "federation",
) -> FlowerResult:
    """Steps 1-4 of the module docstring for one run (``spec``'s result/progress paths
    are set to files in the work folder)."""
    own_dir = work_dir is None
    work = Path(tempfile.mkdtemp(prefix="drivefed-flower-")) if own_dir else Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    spec = replace(spec, result=str(work / "result.json"), progress=str(work / "progress.json"),
                   in_flight=spec.in_flight or int(getattr(federation, "in_flight", 0)))
    for stale in (spec.result, spec.progress):
        Path(stale).unlink(missing_ok=True)
    run_config = spec.write(work / "run-config.toml")
    home = work / "flwr-home"
    env = flower_environment(home)
    from sim.datasets.recorder import results_dir

    env["DRIVEFED_RESULTS"] = str(results_dir().resolve())  # nodes may run in another cwd
    # Ray's session files (sockets, logs) in a folder of this run, removed with it; short,
    # as Ray's Unix socket paths must stay under 108 characters.
    ray_dir = Path(tempfile.mkdtemp(prefix="dfray-", dir="/tmp" if Path("/tmp").is_dir() else None))
    env["RAY_TMPDIR"] = str(ray_dir)
    budget = (STARTUP_BUDGET + spec.connect_timeout + max(spec.connect_timeout, spec.round_timeout)  # connect, identify
              + spec.round_timeout * (spec.rounds + 1))  # the rounds, personalization
    keep = keep_work_dir or not own_dir
    try:
        with ProcessSet(work / "logs", env=env, also_marked_by=[f"FLWR_HOME={home}"]) as procs:
            record, status = _run(procs, federation, home, env, list(spec.vehicles), spec, run_config, app_dir,
                                  budget, progress, desc)
        result = _outcome(record, status, work if keep else None, procs)
    except FederationError as exc:
        if own_dir:
            exc.add_note(f"Flower logs kept in {work / 'logs'}")
        raise
    finally:
        shutil.rmtree(ray_dir, ignore_errors=True)
    if not keep:
        shutil.rmtree(work, ignore_errors=True)
    return result


def _run(procs, federation, home, env, vehicles, spec, run_config, app_dir, budget, progress, desc):
    """Steps 2-3: start, submit, follow; returns (result record or None, (status, details))."""
    started = time.monotonic()
    bar = progress_bar(total=spec.rounds, desc=desc, disable=not progress, leave=False, unit="round")
    try:
        bar.set_postfix_str("starting Flower")
        connection = federation.start(procs, home, vehicles)
        run_id = submit_run(env, connection.name, run_config, connection.federation_config, app_dir)
        logs = stream_logs(procs, connection.name, run_id)
        bar.set_postfix_str(f"run {run_id}: waiting for {len(vehicles)} vehicles")
        status = ("", "")
        superlinks = [p for p in procs.procs if p.name == SUPERLINK]
        while True:
            for superlink in superlinks:  # a SuperLink that died fails the run now, not at the budget
                procs.check_alive(superlink)
            state = _read_json(Path(spec.progress))
            if state and state["round"] > bar.n:
                bar.update(state["round"] - bar.n)
                bar.set_postfix(loss=f"{state['global_loss']:.4f}")
            # The ServerApp writes its result file last. A complete result ends the wait
            # (no `flwr ls` call: each costs a second of CPU); an error result, or a log
            # stream that ended without a result, is explained by the run's status.
            record = _read_json(Path(spec.result))
            if record is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    logs.popen.wait(timeout=LOG_GRACE)  # the run's last log lines: the stream ends with the run
            if record is not None and "params" in record and "error" not in record:
                return record, ("finished:completed", "")
            if record is not None or logs.popen.poll() is not None:
                status = run_status(env, connection.name, run_id)
                if status[0].startswith("finished") or record is not None:
                    return record, status
            if time.monotonic() - started > budget:
                stop_run(env, connection.name, run_id)
                raise FlowerError(
                    f"Flower run {run_id} did not finish within {budget:g} s (status {status[0] or 'unknown'});"
                    f" logs in {procs.log_dir}:\n{_log_tail(procs)}"
                )
            time.sleep(0.2)
    except ProcessError as exc:  # a Flower program exited or never became ready: a failed run, one message
        raise FlowerError(str(exc)) from None
    finally:
        bar.close()


def _outcome(record: dict | None, status: tuple[str, str], kept: Path | None, procs: ProcessSet) -> FlowerResult:
    """Step 4: the result, or the error the run ended with."""
    if record is not None and "error" in record:
        message = record["error"].split(": ", 1)[-1]
        if record.get("error_type") == "FederationError":
            raise FederationError(f"on Flower: {message}")
        raise FlowerError(f"Flower run failed: {record['error']}")
    if status[0] != "finished:completed" or record is None or "params" not in record:
        raise FlowerError(f"Flower run ended {status[0] or 'unknown'} ({status[1]}) without a result;"
                          f" last log lines:\n{_log_tail(procs)}")
    result = result_from_record(record, kept)
    if result.absent:
        log.warning("vehicles %s took no part in the Flower run (no node by the connect deadline); it went on"
                    " with %s", result.absent, list(result.fleet))
    return result
