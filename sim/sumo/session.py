"""One SUMO session: the options every run starts SUMO with, its start and stop, the calls of a step, the
events SUMO reports each step and the check of SUMO's state against the motion drivefed commanded.

Every SUMO run of ``sim`` is a :class:`Session`: the platoons whose speeds drivefed commands
(:mod:`sim.sumo.loop`, behind :func:`sim.sumo.engine.simulate` and :func:`sim.sumo.batch.run_batch`)
and a SUMO network with AVs attached (:func:`sim.traffic.run.run_network`), where SUMO drives the
other vehicles.

- **Options** (:func:`sumo_command`): ``--collision.action warn`` with
  ``--collision.mingap-factor 0`` (only real bumper overlap counts; a collision is reported,
  never resolved by SUMO), no step log, no warnings, the seed; for commanded motion also
  ``--step-method.ballistic`` (x += dt·(v_old + v_new)/2, the trapezoid the loop keeps) and
  teleports off (the ring keeps them off too).
- **Start** (:class:`Session`): libsumo (in this process) or TraCI (a child, for ``sumo-gui``);
  a SUMO that cannot start is a :class:`SumoStartError` with SUMO's own words, not libsumo's
  bare "Process Error". **Stop**: :meth:`Session.run` closes SUMO whatever happens and turns a
  TraCI failure during the run into a :class:`SimulationError`.
- **A step**: the raw libsumo calls where there are (``vehicle_setSpeed``, ``simulation_step``,
  the event counts): the Python wrappers add a frame per call (~30 % of a setSpeed) and
  ``simulationStep``'s step-listener dispatch, which drivefed does not use.
- **Events**: :class:`Onsets` keeps which collisions began this step (SUMO reports a collision
  every step the bumpers overlap); teleports and arrivals are counted by SUMO.
- **The check** (:meth:`Session.verify`): SUMO's lane positions and speeds of the commanded
  vehicles equal the positions and speeds drivefed keeps, to :data:`POSITION_TOLERANCE` and
  :data:`SPEED_TOLERANCE`.
"""
from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Hashable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import sumo

POSITION_TOLERANCE = 1e-6  # m, SUMO vs the loop's bookkeeping
SPEED_TOLERANCE = 1e-9  # m/s, SUMO vs the loop's bookkeeping
TRACI_RETRIES = 10


class SimulationError(RuntimeError):
    """SUMO failed or a vehicle collided; the message names the vehicle, time and gap."""


class SumoStartError(SimulationError):
    """SUMO did not start: ``reason`` is SUMO's own message, ``str()`` says which run it was."""

    def __init__(self, name: str, reason: str):
        super().__init__(f"SUMO failed to start ({name}): {reason}")
        self.reason = reason


def sumo_api(backend: str, gui: bool = False):
    """The libsumo or the traci module (``gui`` needs traci)."""
    if backend == "libsumo":
        if gui:
            raise ValueError("gui=True needs backend='traci' (libsumo runs SUMO in-process without a GUI)")
        import libsumo
        return libsumo
    if backend == "traci":
        import traci
        return traci
    raise ValueError(f"backend must be 'libsumo' or 'traci', got {backend!r}")


def sumo_command(binary: str, inputs: Sequence[str], *, step_length: float, seed: int, ballistic: bool = True,
                 teleports: bool = False) -> list[str]:
    """SUMO's command line: ``binary``, the ``inputs`` (``--net-file``, route and additional files, a
    configuration) and the options of every drivefed run (module doc). ``ballistic``: SUMO's ballistic position
    update (the trapezoid commanded motion keeps); ``teleports``: SUMO may teleport a vehicle stuck for 300 s
    (its default; off for commanded motion and the ring)."""
    cmd = [binary, *inputs, "--step-length", repr(float(step_length)), "--begin", "0", "--seed", str(int(seed) % 2**31),
           "--collision.action", "warn", "--collision.mingap-factor", "0",
           "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true"]
    if ballistic:
        cmd += ["--step-method.ballistic", "true"]
    if not teleports:
        cmd += ["--time-to-teleport", "-1"]
    return cmd


def start_sumo(api, backend: str, binary: str, cmd: list[str]) -> None:
    """Start SUMO; on failure raise :class:`SimulationError` with SUMO's own message.

    libsumo runs SUMO in this process, which prints why it cannot start on fd 2: that fd is
    captured during the start (and passed on unchanged if SUMO starts). TraCI runs SUMO as
    a child, whose ``--error-log`` is complete once it has exited.
    """
    if backend == "traci":
        with tempfile.TemporaryDirectory(prefix="drivefed-sumo-") as logdir:
            log = Path(logdir) / "errors.log"
            try:
                # traci retries a socket connection ~60 times by default; a SUMO that died at
                # start (bad option, no display) should fail within seconds instead
                api.start([binary, "--error-log", str(log), *cmd[1:]], numRetries=TRACI_RETRIES)
            except Exception as exc:
                raise SimulationError(_one_line(log.read_bytes() if log.exists() else b"") or str(exc)) from None
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            api.start(cmd)
        except Exception as exc:
            failure = exc
        else:
            failure = None
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read()
    if failure is not None:
        raise SimulationError(_one_line(text) or str(failure))
    if text:
        os.write(2, text)


def close_sumo(api) -> None:
    """End the SUMO session of ``api``; one a SUMO failure already closed is left as it is."""
    try:
        api.close()
    except Exception:  # already closed by a SUMO failure; nothing left to release
        pass


def _one_line(text: bytes) -> str:
    """SUMO's messages on one line ("Error: ... In file ... At line/column ..."), at most 1000 characters."""
    lines = text.decode("utf-8", errors="replace").splitlines()
    return " ".join(line.strip() for line in lines if line.strip())[:1000]


class Session:
    """A started SUMO (``cmd`` of :func:`sumo_command`; ``name`` says which run in a start failure): the calls of
    a step as attributes, closed by :meth:`run`. Raises :class:`SumoStartError` when SUMO does not start."""

    def __init__(self, api, backend: str, cmd: list[str], name: str):
        os.environ.setdefault("SUMO_HOME", sumo.SUMO_HOME)
        try:
            start_sumo(api, backend, cmd[0], cmd)
        except SimulationError as exc:
            raise SumoStartError(name, str(exc)) from None
        self.api = api
        self.failures = tuple(e for e in (getattr(api, "TraCIException", None), getattr(api, "FatalTraCIError", None))
                              if isinstance(e, type))
        raw = getattr(getattr(api, "libsumo", None), "_libsumo", None)
        if raw is not None and hasattr(raw, "vehicle_setSpeed"):
            self.set_speed, self.step = raw.vehicle_setSpeed, raw.simulation_step
            self.get_speed, self.get_position = raw.vehicle_getSpeed, raw.vehicle_getLanePosition
            self.get_accel = raw.vehicle_getAcceleration
            self.colliding, self.teleports, self.arrived = (raw.simulation_getCollidingVehiclesNumber,
                                                            raw.simulation_getStartingTeleportNumber,
                                                            raw.simulation_getArrivedNumber)
        else:
            vehicle, simulation = api.vehicle, api.simulation
            self.set_speed, self.step = vehicle.setSpeed, api.simulationStep
            self.get_speed, self.get_position, self.get_accel = (vehicle.getSpeed, vehicle.getLanePosition,
                                                                 vehicle.getAcceleration)
            self.colliding, self.teleports, self.arrived = (simulation.getCollidingVehiclesNumber,
                                                            simulation.getStartingTeleportNumber,
                                                            simulation.getArrivedNumber)

    @contextmanager
    def run(self, what: str) -> Iterator["Session"]:
        """The session's run (``what`` names it in a failure): a TraCI failure inside is a
        :class:`SimulationError` "SUMO failed during <what>: ..."; SUMO is closed on leaving."""
        try:
            yield self
        except self.failures as exc:
            raise SimulationError(f"SUMO failed during {what}: {exc}") from None
        finally:
            close_sumo(self.api)

    def collisions(self) -> list:
        """SUMO's collision reports of the last step (``collider``, ``victim``; one a step while they overlap)."""
        return self.api.simulation.getCollisions()

    def verify(self, ids: Sequence[str], labels: Sequence[str], pos: np.ndarray, speed: np.ndarray, t: float) -> None:
        """SUMO's lane positions and speeds of the vehicles ``ids`` must equal ``pos`` (m) and ``speed`` (m/s);
        else :class:`SimulationError` naming the vehicle by its ``labels`` entry."""
        vehicle = self.api.vehicle
        sumo_pos = np.fromiter(map(vehicle.getLanePosition, ids), float, len(ids))
        sumo_speed = np.fromiter(map(vehicle.getSpeed, ids), float, len(ids))
        dp = np.abs(sumo_pos - pos)
        dv = np.abs(sumo_speed - speed)
        if dp.max() > POSITION_TOLERANCE or dv.max() > SPEED_TOLERANCE:
            i = int(np.argmax(dp / POSITION_TOLERANCE + dv / SPEED_TOLERANCE))
            raise SimulationError(f"SUMO diverged from the commanded motion: vehicle {labels[i]!r} at t={t:.2f} s: "
                                  f"SUMO pos {sumo_pos[i]:.6f} m speed {sumo_speed[i]:.9f} m/s, "
                                  f"engine pos {pos[i]:.6f} m speed {speed[i]:.9f} m/s")


class Onsets:
    """Which collisions began this step: SUMO reports one every step the bumpers overlap, an onset is a key (a
    collider, or a (collider, victim) pair) reported now and not the step before."""

    def __init__(self) -> None:
        self.before: set[Hashable] = set()

    def new(self, keys: Iterable[Hashable]) -> list[Hashable]:
        """This step's keys (in order, a key reported twice listed twice) that the step before did not report; a step
        without collisions is ``new(())``."""
        keys = list(keys)
        out = [k for k in keys if k not in self.before]
        self.before = set(keys)
        return out
