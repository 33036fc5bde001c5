"""One SUMO session: a leader driven through a speed profile and a platoon of controlled followers
(:func:`simulate`), or several such platoons side by side, each on its own road (:func:`simulate_platoons`).

Timing (SUMO 1.28, ``--step-method.ballistic``): the engine inserts every vehicle in a
first ``simulationStep`` (row 0, t = 0: the insertion state). In each later step it asks
every controller for the speed its followers must have at the end of the step, sends
those speeds (and the leader's profile speed) with ``setSpeed`` before
``simulationStep()``, and SUMO moves each vehicle by dt·(v_old + v_new)/2. Speed mode 32
(SUMO's "all checks off": no safe-speed, accel, decel or right-of-way checks) makes SUMO
execute the commanded speeds exactly; mode 0 behaves the same on this junction-free road,
while the default 31 overrides a follower that closes in (its safe speed brakes harder
than commanded: the collision tests fail under it). The vType's accel/decel/emergencyDecel
(1000 m/s²) and max speed (70 m/s) never clamp a command. SUMO's collision detection stays on
(``--collision.action warn``, ``--collision.mingap-factor 0``: only real bumper overlap
counts) and is polled every step, teleports are off.

The engine keeps each vehicle's position by the same trapezoid update, so it does not read
SUMO's state back on the hot path: every ``verify_every`` steps and at the end it compares
SUMO's positions and speeds with its own (1e-6 m, 1e-9 m/s) and fails on any divergence.
The trajectory's numbers are therefore the engine's, equal to SUMO's to that tolerance.

Platoon: follower i follows follower i−1 (follower 0 the leader). A controller sees its
predecessor's speed and acceleration at the start of the step and holds that acceleration
over the step (a sampled-data controller); the gap it sees next step is SUMO's.
"""
from __future__ import annotations

import collections
import os
import sys
import tempfile
import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import sumo

from sim.config.arguments import ArgumentError
from sim.sumo.controllers import Controller, FollowerState, LinearACC
from sim.sumo.network import EDGE_ID, LANE_SPEED, road_network, roads_network, sumo_binary

ROAD_MARGIN = 50.0  # m of road kept behind the last follower and ahead of the leader's end point
POSITION_TOLERANCE = 1e-6  # m, SUMO vs engine
SPEED_TOLERANCE = 1e-9  # m/s, SUMO vs engine
WIDE_LIMIT = 1000.0  # m/s² for vType accel/decel/emergencyDecel: never clamps a command
LEADER_ID = "L"
TRACI_RETRIES = 10


class SimulationError(RuntimeError):
    """SUMO failed or a vehicle collided; the message names the vehicle, time and gap."""


@dataclass(frozen=True)
class Follower:
    """One controlled follower: its name, controller, length (m), initial gap (m), speed (m/s), acceleration (m/s²).

    ``initial_speed`` None: the leader's initial speed v_L(0) (a replay of a recording
    starts from the recorded speed instead). ``initial_gap`` None: the controller's
    ``equilibrium_gap(v0)`` at the follower's initial speed v0. ``initial_accel``: the
    ``FollowerState.accel`` the controller's ``reset`` sees (a recording's a(0); 0 from
    rest or equilibrium); a controller with its own ``accel`` (e.g. a law with actuator
    lag) reports it from reset on.

    ``controller``: any object with ``reset(state)`` and ``command(state, dt)``
    (:class:`~sim.sumo.controllers.Controller`); a learned driver model drives through
    ``federated.controller(model)``. A controller without ``equilibrium_gap`` (a learned one)
    needs ``initial_gap``. Else :class:`~sim.config.arguments.ArgumentError` naming the argument.
    """

    name: str
    controller: Controller
    length: float = 5.0
    initial_gap: float | None = None
    initial_speed: float | None = None
    initial_accel: float = 0.0

    def __post_init__(self) -> None:
        ctrl = self.controller
        if not (callable(getattr(ctrl, "reset", None)) and callable(getattr(ctrl, "command", None))):
            got = type(ctrl).__name__
            if hasattr(ctrl, "predict_dist") or hasattr(ctrl, "accel_command"):
                raise ArgumentError("controller", f"follower {self.name!r}: a driver model ({got}) is not a controller: "
                                                  "use federated.controller(model)")
            raise ArgumentError("controller", f"follower {self.name!r}: must have reset(state) and command(state, dt) "
                                              f"(sim.sumo.controllers.Controller), got {got}")
        if self.initial_gap is None and not hasattr(ctrl, "equilibrium_gap"):
            raise ArgumentError("initial_gap", f"follower {self.name!r}: missing: its controller ({type(ctrl).__name__}) "
                                               "has no equilibrium_gap(speed) to start it at, so give initial_gap, the "
                                               f"bumper-to-bumper gap (m) at t = 0: Follower({self.name!r}, controller, "
                                               "initial_gap=20.0)")


@dataclass(frozen=True)
class CollisionRecord:
    """A follower overlapping its leader: ``gap`` (m, < 0) at ``time`` (s)."""

    vehicle: str
    leader: str
    time: float
    gap: float


@dataclass(frozen=True)
class Trajectory:
    """Every vehicle's motion at t_k = k·dt. Follower arrays are (T, n), in platoon order."""

    step_length: float
    time: np.ndarray
    leader_speed: np.ndarray
    leader_accel: np.ndarray  # over the step starting at t_k (the profile's uniform acceleration)
    leader_pos: np.ndarray  # m, SUMO lane position of the front bumper
    follower_names: tuple[str, ...]
    speed: np.ndarray
    accel: np.ndarray
    gap: np.ndarray  # m, bumper-to-bumper to the vehicle ahead
    pos: np.ndarray
    collisions: tuple[CollisionRecord, ...] = ()
    timings: dict[str, float] = field(default_factory=dict)

    def index(self, name: str) -> int:
        try:
            return self.follower_names.index(name)
        except ValueError:
            raise KeyError(f"no follower {name!r} in this trajectory (followers: {self.follower_names})") from None

    def predecessor_speed(self, i: int) -> np.ndarray:
        """Speed (m/s) of the vehicle ahead of follower i."""
        return self.leader_speed if i == 0 else self.speed[:, i - 1]

    def predecessor_accel(self, i: int) -> np.ndarray:
        return self.leader_accel if i == 0 else self.accel[:, i - 1]

    def follower(self, which: int | str) -> "Trajectory":
        """Follower ``which`` (index or name) alone, its predecessor as the leader: what its
        dataset CSV holds (:func:`sim.datasets.recorder.trajectory_csv`). Arrays (T, 1)."""
        i = self.index(which) if isinstance(which, str) else int(which)
        name = self.follower_names[i]
        return Trajectory(
            step_length=self.step_length, time=self.time, leader_speed=self.predecessor_speed(i),
            leader_accel=self.predecessor_accel(i), leader_pos=self.leader_pos if i == 0 else self.pos[:, i - 1],
            follower_names=(name,), speed=self.speed[:, i : i + 1], accel=self.accel[:, i : i + 1],
            gap=self.gap[:, i : i + 1], pos=self.pos[:, i : i + 1],
            collisions=tuple(c for c in self.collisions if c.vehicle == name))


def sumo_api(backend: str, gui: bool):
    if backend == "libsumo":
        if gui:
            raise ValueError("gui=True needs backend='traci' (libsumo runs SUMO in-process without a GUI)")
        import libsumo
        return libsumo
    if backend == "traci":
        import traci
        return traci
    raise ValueError(f"backend must be 'libsumo' or 'traci', got {backend!r}")


def _check_leader(leader_speeds: Any) -> np.ndarray:
    v = np.asarray(leader_speeds, dtype=float)
    if v.ndim != 1 or v.size < 2:
        raise ValueError(f"leader_speeds must be a 1-d array of at least 2 speeds, got shape {v.shape}")
    bad = np.flatnonzero(~np.isfinite(v) | (v < 0))
    if bad.size:
        raise ValueError(f"leader_speeds[{bad[0]}] = {v[bad[0]]} is not a finite speed >= 0")
    return v


def _initial_speeds(followers: Sequence[Follower], vl0: float) -> np.ndarray:
    """[v_L(0), v_1(0), …] (m/s): each follower's ``initial_speed``, else the leader's."""
    speeds = [vl0]
    for f in followers:
        v = vl0 if f.initial_speed is None else float(f.initial_speed)
        if not np.isfinite(v) or v < 0 or v > LANE_SPEED:
            raise ValueError(f"follower {f.name!r}: initial speed must be a finite value in [0, {LANE_SPEED}] m/s, "
                             f"got {f.initial_speed}")
        speeds.append(v)
    return np.asarray(speeds, dtype=float)


def _initial_accels(followers: Sequence[Follower]) -> np.ndarray:
    """[a_1(0), …] (m/s²): each follower's ``initial_accel``."""
    accels = np.array([float(f.initial_accel) for f in followers], dtype=float)
    bad = np.flatnonzero(~np.isfinite(accels))
    if bad.size:
        raise ValueError(f"follower {followers[bad[0]].name!r}: initial accel must be finite, "
                         f"got {followers[bad[0]].initial_accel}")
    return accels


def _initial_gaps(followers: Sequence[Follower], speeds0: np.ndarray) -> np.ndarray:
    gaps = []
    for f, v0 in zip(followers, speeds0[1:].tolist()):
        # Follower checked that a controller without equilibrium_gap has an initial_gap
        gap = float(f.initial_gap) if f.initial_gap is not None else float(f.controller.equilibrium_gap(v0))
        if not np.isfinite(gap) or gap < 0:
            raise ValueError(f"follower {f.name!r}: initial gap must be a finite value >= 0 m, got {gap}")
        gaps.append(gap)
    return np.asarray(gaps)


@dataclass(frozen=True)
class Platoon:
    """One independent run of :func:`simulate_platoons`: a leader profile (m/s at t_k = k·dt)
    and the followers behind it, first follower first."""

    leader_speeds: Sequence[float] | np.ndarray
    followers: Sequence[Follower]
    leader_length: float = 5.0


@dataclass
class _Prepared:
    """A platoon checked and placed: its leader speeds, followers, lengths, initial state, positions."""

    speeds: np.ndarray  # (T,) leader
    followers: Sequence[Follower]
    names: list[str]
    lengths: np.ndarray  # (n+1,) leader first
    speeds0: np.ndarray  # (n+1,)
    accels0: np.ndarray  # (n,)
    pos: np.ndarray  # (n+1,) front bumpers at t = 0
    road: float  # m of road it needs


def _prepare(platoon: Platoon, dt: float) -> _Prepared:
    vl = _check_leader(platoon.leader_speeds)
    followers = platoon.followers
    if not followers:
        raise ValueError("simulate needs at least one follower")
    names = [f.name for f in followers]
    if len(set(names)) != len(names):
        raise ValueError(f"follower names must be unique, got {names}")
    n = len(followers)
    lengths = np.array([platoon.leader_length] + [f.length for f in followers], dtype=float)
    speeds0 = _initial_speeds(followers, float(vl[0]))
    accels0 = _initial_accels(followers)  # checked before SUMO starts
    gaps0 = _initial_gaps(followers, speeds0)
    # front-bumper positions: the last follower starts ROAD_MARGIN + its length from the road start
    pos = np.empty(n + 1)
    pos[n] = ROAD_MARGIN + lengths[n]
    for i in range(n - 1, -1, -1):
        pos[i] = pos[i + 1] + gaps0[i] + lengths[i]
    if vl.max() > LANE_SPEED:
        raise ValueError(f"leader speed {vl.max()} m/s exceeds the road's {LANE_SPEED} m/s")
    leader_distance = float(np.sum(vl[:-1] + vl[1:]) * dt / 2)
    return _Prepared(vl, followers, names, lengths, speeds0, accels0, pos, pos[0] + leader_distance + ROAD_MARGIN)


def simulate(leader_speeds: Sequence[float] | np.ndarray, followers: Sequence[Follower], *,
             step_length: float, seed: int = 0, backend: str = "libsumo", gui: bool = False,
             on_collision: str = "raise", leader_length: float = 5.0, verify_every: int = 10,
             gui_delay_ms: int = 100, timings: bool = False) -> Trajectory:
    """Drive a leader through ``leader_speeds`` (m/s at t_k = k·step_length) with a platoon behind it.

    ``on_collision``: "raise" fails with :class:`SimulationError` at the first collision;
    "record" keeps going and lists every collision onset in ``Trajectory.collisions``.
    ``verify_every``: steps between checks of SUMO's state against the engine's (0: only
    at the end). ``timings``: measure where the step loop's time goes (``Trajectory.timings``, s).
    """
    return _simulate([Platoon(leader_speeds, followers, leader_length)], step_length=step_length, seed=seed,
                     backend=backend, gui=gui, on_collision=on_collision, verify_every=verify_every,
                     gui_delay_ms=gui_delay_ms, timings=timings)[0]


def simulate_platoons(platoons: Sequence[Platoon], *, step_length: float, seed: int = 0, backend: str = "libsumo",
                      on_collision: str = "raise", verify_every: int = 10) -> list[Trajectory]:
    """Several independent platoons in one SUMO session, each on its own road; one Trajectory each.

    Each platoon's numbers are those :func:`simulate` gives it alone (bit for bit on one
    machine): the same placement, trapezoid bookkeeping and controller calls on the same values, and a
    controller object shared by followers of several platoons is called once a step with
    all of their states (so it can step many models as one computation). The session's
    per-step cost (SUMO's step, the bookkeeping) is paid once for all of them. Platoons of
    different lengths: a shorter one's leader holds its last speed to the end of the
    longest and its trajectory is cropped to its own rows (later steps cannot change
    earlier ones; collisions after its end are not its). The collisions are SUMO's reports,
    which depend on the whole network (SUMO checks lane by lane as vehicles move): a platoon
    that collides may list other onsets than alone, though its motion is the same; a caller
    that needs the onsets it has alone drives it alone. Any failure (a teleport, a
    vehicle at the road's end, a bad command) fails the whole call: rerun the platoons
    alone to tell which one failed.
    """
    if not platoons:
        return []
    return _simulate(list(platoons), step_length=step_length, seed=seed, backend=backend, gui=False,
                     on_collision=on_collision, verify_every=verify_every, gui_delay_ms=0, timings=False)


def _simulate(platoons: list[Platoon], *, step_length, seed, backend, gui, on_collision, verify_every, gui_delay_ms,
              timings) -> list[Trajectory]:
    if on_collision not in ("raise", "record"):
        raise ValueError(f"on_collision must be 'raise' or 'record', got {on_collision!r}")
    dt = float(step_length)
    if len(platoons) == 1:
        prepared = [_prepare(platoons[0], dt)]
        net = road_network(prepared[0].road)
    else:
        prepared = []
        for r, platoon in enumerate(platoons):
            try:
                prepared.append(_prepare(platoon, dt))
            except ValueError as exc:
                raise ValueError(f"platoon {r}: {exc}") from None
        steps = max(p.speeds.size for p in prepared)  # a shorter leader holds its last speed to the end
        net = roads_network(len(prepared), max(p.road + float(p.speeds[-1]) * dt * (steps - p.speeds.size)
                                               for p in prepared))

    api = sumo_api(backend, gui)
    binary = sumo_binary("sumo-gui" if gui else "sumo")
    cmd = [binary, "--net-file", str(net), "--step-length", repr(dt), "--begin", "0",
           "--step-method.ballistic", "true", "--collision.action", "warn",
           "--collision.mingap-factor", "0", "--time-to-teleport", "-1", "--seed", str(int(seed) % 2**31),
           "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true"]
    if gui:
        cmd += ["--start", "true", "--quit-on-end", "true", "--delay", str(gui_delay_ms)]
    os.environ.setdefault("SUMO_HOME", sumo.SUMO_HOME)
    if gui and os.name == "posix" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise SimulationError("sumo-gui needs a display, and neither DISPLAY nor WAYLAND_DISPLAY is set")
    try:
        start_sumo(api, backend, binary, cmd)
    except Exception as exc:  # libsumo raises TraCIException / FatalTraCIError on a bad start
        raise SimulationError(f"SUMO failed to start ({binary}): {exc}") from None
    sumo_errors = tuple(e for e in (getattr(api, "TraCIException", None), getattr(api, "FatalTraCIError", None))
                        if isinstance(e, type))
    try:
        return _run(api, _Layout(prepared), dt, on_collision, verify_every, timings)
    except sumo_errors as exc:
        raise SimulationError(f"SUMO failed during the run: {exc}") from None
    finally:
        close_sumo(api)


def close_sumo(api) -> None:
    """End the SUMO session of ``api``; one a SUMO failure already closed is left as it is."""
    try:
        api.close()
    except Exception:  # already closed by a SUMO failure; nothing left to release
        pass


def start_sumo(api, backend: str, binary: str, cmd: list[str]) -> None:
    """Start SUMO; on failure raise with SUMO's own message, not libsumo's bare "Process Error".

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


def _one_line(text: bytes) -> str:
    """SUMO's messages on one line ("Error: ... In file ... At line/column ..."), at most 1000 characters."""
    lines = text.decode("utf-8", errors="replace").splitlines()
    return " ".join(line.strip() for line in lines if line.strip())[:1000]


def commanded_vtypes(api, lengths: np.ndarray, dt: float) -> dict[float, str]:
    """One vType ``t<i>`` per distinct vehicle length for vehicles whose speed we command:
    no min gap, limits wide open, no speed deviation; {length (m): vType id}."""
    vtypes: dict[float, str] = {}
    for length in sorted(set(lengths.tolist())):
        vt = f"t{len(vtypes)}"
        api.vehicletype.copy("DEFAULT_VEHTYPE", vt)
        api.vehicletype.setLength(vt, length)
        api.vehicletype.setMinGap(vt, 0.0)
        api.vehicletype.setMaxSpeed(vt, LANE_SPEED)
        api.vehicletype.setAccel(vt, WIDE_LIMIT)
        api.vehicletype.setDecel(vt, WIDE_LIMIT)
        api.vehicletype.setEmergencyDecel(vt, WIDE_LIMIT)
        api.vehicletype.setSpeedFactor(vt, 1.0)
        api.vehicletype.setSpeedDeviation(vt, 0.0)
        api.vehicletype.setTau(vt, dt)  # insertion's safe-speed check only; the controller drives
        api.vehicletype.setImperfection(vt, 0.0)  # no Krauss dawdling draws: SUMO's model is overridden anyway
        vtypes[length] = vt
    return vtypes


class _Layout:
    """The flat vehicle layout of one session: per platoon its leader, then its followers.

    One platoon keeps the single-run layout (ids ``L``, ``0``..``n-1``; the vehicle ahead of
    follower i is column i, so its columns are slices, views without copies); several
    put each on road ``e<r>`` (ids ``L<r>``, ``<r>.<i>``) and index their columns.
    """

    def __init__(self, prepared: list[_Prepared]):
        self.prepared = prepared
        self.single = len(prepared) == 1
        self.steps = max(p.speeds.size for p in prepared)
        lead, fol, pred, run_of = [], [], [], []
        ids, labels, routes, follower_labels = [], [], [], []
        for r, p in enumerate(prepared):
            base = len(ids)
            lead.append(base)
            ids.append(LEADER_ID if self.single else f"{LEADER_ID}{r}")
            labels.append("leader" if self.single else f"leader of platoon {r}")
            for i, name in enumerate(p.names):
                fol.append(base + 1 + i)
                pred.append(base + i)
                run_of.append(r)
                ids.append(str(i) if self.single else f"{r}.{i}")
                labels.append(name if self.single else f"{name} (platoon {r})")
                follower_labels.append(labels[-1])
            routes += ["r" if self.single else f"r{r}"] * (len(p.names) + 1)
        self.lead_cols, self.fol_cols, self.pred_cols = map(np.asarray, (lead, fol, pred))
        self.run_of = np.asarray(run_of)
        self.ids, self.labels, self.routes, self.follower_labels = ids, labels, routes, follower_labels
        self.edges = {"r": EDGE_ID} if self.single else {f"r{r}": f"e{r}" for r in range(len(prepared))}
        self.followers = [f for p in prepared for f in p.followers]
        self.lengths = np.concatenate([p.lengths for p in prepared])
        self.speeds0 = np.concatenate([p.speeds0 for p in prepared])
        self.accels0 = np.concatenate([p.accels0 for p in prepared])
        self.pos = np.concatenate([p.pos for p in prepared])
        # the q = pos + Σ lengths ahead offsets, per platoon
        self.offset = np.concatenate([np.concatenate([[0.0], np.cumsum(p.lengths[:-1])]) for p in prepared])
        # a follower's columns and its predecessor's: slices for one platoon
        self.fol = slice(1, None) if self.single else self.fol_cols
        self.pred = slice(None, -1) if self.single else self.pred_cols
        self.follower_range = []  # platoon r's followers: a slice of the follower list
        start = 0
        for p in prepared:
            self.follower_range.append(slice(start, start + len(p.names)))
            start += len(p.names)


def _insert(api, layout: _Layout, dt: float) -> None:
    for route, edge in layout.edges.items():
        api.route.add(route, [edge])
    vtypes = commanded_vtypes(api, layout.lengths, dt)
    for vid, route, length, p, v0 in zip(layout.ids, layout.routes, layout.lengths.tolist(), layout.pos.tolist(),
                                         layout.speeds0.tolist()):
        api.vehicle.add(vid, route, typeID=vtypes[length], depart="now", departLane="0",
                        departPos=repr(p), departSpeed=repr(v0))
    api.simulationStep()
    present = set(api.vehicle.getIDList())
    missing = [label for vid, label in zip(layout.ids, layout.labels) if vid not in present]
    if missing:
        raise SimulationError(f"SUMO did not insert vehicle(s) {missing[:5]} at t=0 s: the initial gap must be "
                              f"at least speed × step length (SUMO's insertion safety check)")
    for vid in layout.ids:
        api.vehicle.setSpeedMode(vid, 32)
        api.vehicle.setLaneChangeMode(vid, 0)


def _groups(followers: Sequence[Follower]) -> list[tuple[Controller, np.ndarray | None]]:
    """(controller, follower indices) per distinct controller object; indices None = all, in order."""
    by_id: dict[int, tuple[Controller, list[int]]] = {}
    for i, f in enumerate(followers):
        by_id.setdefault(id(f.controller), (f.controller, []))[1].append(i)
    groups = [(c, np.asarray(ix)) for c, ix in by_id.values()]
    if len(groups) == 1:
        return [(groups[0][0], None)]
    return groups


def _run(api, layout: _Layout, dt, on_collision, verify_every, timings):
    steps, single = layout.steps, layout.single
    n, ids = len(layout.followers), layout.ids
    _insert(api, layout, dt)
    _verify(api, ids, layout.labels, layout.pos, layout.speeds0, 0.0)

    # The loop tracks q = pos + Σ_{j<i} length_j: then gap_i = q_{i} − q_{i+1} in one
    # subtraction, and q moves by the same trapezoid as pos. Every row of the record
    # arrays is written once and then only read, so the FollowerState arrays handed to
    # controllers (views of those rows) stay valid for a controller that keeps them.
    offset, fol, pred = layout.offset, layout.fol, layout.pred
    width = offset.size
    al_rows = []
    for p in layout.prepared:  # leader acceleration logged in row k: over [t_k, t_k+1]
        al = np.diff(p.speeds) / dt
        al_rows.append(np.append(al, al[-1]))
    rec_speed = np.empty((steps, width))  # per platoon its leader's column, then its followers'
    rec_accel = np.empty((steps, width))
    rec_q = np.empty((steps, width))
    rec_gap = np.empty((steps, n))
    rec_speed[0] = layout.speeds0
    rec_accel[0, fol] = layout.accels0
    for col, p, al_row in zip(layout.lead_cols.tolist(), layout.prepared, al_rows):
        # the leaders' columns are known up front: no per-step writes (a shorter one holds its last speed)
        rec_speed[:, col] = p.speeds[-1]
        rec_speed[:p.speeds.size, col] = p.speeds
        rec_accel[:, col] = 0.0
        rec_accel[:p.speeds.size, col] = al_row
    rec_q[0] = layout.pos + offset
    np.subtract(rec_q[0, pred], rec_q[0, fol], out=rec_gap[0])
    # per controller: its followers (None: all), their columns and their predecessors' (slices for all)
    groups = [(ctrl, ix, *((fol, pred) if ix is None else (layout.fol_cols[ix], layout.pred_cols[ix])))
              for ctrl, ix in _groups(layout.followers)]
    labels = layout.follower_labels
    for ctrl, ix, own, ahead in groups:
        st = _state(0.0, rec_gap[0], rec_speed[0], rec_accel[0], ix, own, ahead)
        ctrl.reset(st)
        a0 = getattr(ctrl, "accel", None)
        if a0 is not None and np.shape(a0) == st.speed.shape:
            rec_accel[0, own] = a0
    # One advance(k) per controller: reads row k of the records, writes its followers' row k+1.
    # A controller driving the whole platoon that has a bind() fast path (LinearACC, the
    # learned controller) writes the records directly: the same numbers as command(), ~5 µs
    # a step cheaper at N=10 (see LinearACC.bind).
    steppers = [ctrl.bind(rec_gap, rec_speed, rec_accel, dt) if single and ix is None and _binds(ctrl)
                else _stepper(ctrl, ix, own, ahead, labels, rec_gap, rec_speed, rec_accel, dt)
                for ctrl, ix, own, ahead in groups]
    advance = steppers[0] if len(steppers) == 1 else lambda k: [adv(k) for adv in steppers]

    # The bookkeeping's ufuncs take out positionally and multiply by an array, not a Python
    # float (measured, n = 10: ~0.2 µs less per call each; the same products bit for bit)
    half_dt = np.full(width, dt / 2)
    trapezoid = np.empty(width)
    q_front, q_back = (rec_q[:, :-1], rec_q[:, 1:]) if single else (None, None)  # gap row k = q_front[k] − q_back[k]
    add, multiply, subtract = np.add, np.multiply, np.subtract
    collisions: list[tuple[int, CollisionRecord]] = []
    colliding_before: set[str] = set()
    fast = _fast_calls(api)
    set_speed, step = fast["set_speed"], fast["step"]
    n_colliding, n_teleports, n_arrived = fast["colliding"], fast["teleports"], fast["arrived"]
    sim = api.simulation
    sink = collections.deque(maxlen=0)
    label = dict(zip(ids, layout.labels))
    follower_of = {vid: j for j, vid in enumerate(ids[c] for c in layout.fol_cols.tolist())}
    ends = [p.speeds.size - 1 for p in layout.prepared]  # each platoon's last row
    clock = _time.perf_counter
    spent = dict.fromkeys(("controller", "set_speed", "sumo_step", "bookkeeping", "checks"), 0.0)
    verify_at = set(range(verify_every, steps, verify_every)) if verify_every else set()
    if not single:
        verify_at |= set(ends)
    verify_at.discard(steps - 1)  # checked after the loop
    speed, q = rec_speed[0], rec_q[0]
    t_loop = clock()

    for k in range(steps - 1):
        k1 = k + 1
        if timings:
            t0 = clock()
        advance(k)
        new_speed = rec_speed[k1]
        if timings:
            t1 = clock()
            spent["controller"] += t1 - t0
        sink.extend(map(set_speed, ids, new_speed.tolist()))  # every leader (its profile speed) and follower
        if timings:
            t2 = clock()
            spent["set_speed"] += t2 - t1
        step(0.0)
        if timings:
            t3 = clock()
            spent["sumo_step"] += t3 - t2
        # SUMO's ballistic update, x += dt·(v_old + v_new)/2
        add(speed, new_speed, trapezoid)
        multiply(trapezoid, half_dt, trapezoid)
        q_old, q = q, rec_q[k1]
        add(q_old, trapezoid, q)
        if single:
            subtract(q_front[k1], q_back[k1], rec_gap[k1])
        else:
            subtract(q[pred], q[fol], rec_gap[k1])
        speed = new_speed
        if timings:
            t4 = clock()
            spent["bookkeeping"] += t4 - t3
        if n_colliding():
            colliding_before = _collisions(sim, follower_of, layout, rec_gap[k1], k1, dt, ends, colliding_before,
                                           collisions, on_collision)
        elif colliding_before:
            colliding_before = set()
        if n_teleports():
            gaps = {label[v]: round(float(rec_gap[k1, follower_of[v]]), 3)
                    for v in sim.getStartingTeleportIDList() if v in follower_of}
            raise SimulationError(f"SUMO teleported vehicle(s) at t={k1 * dt:.2f} s (vehicle: gap m): {gaps}")
        if n_arrived():
            who = [label[v] for v in sim.getArrivedIDList()]
            raise SimulationError(f"vehicle(s) {who} reached the end of the road at t={k1 * dt:.2f} s "
                                  f"(a follower overtook its leader?)")
        if k1 in verify_at:
            _verify(api, ids, layout.labels, q - offset, new_speed, k1 * dt)
        if timings:
            spent["checks"] += clock() - t4
    loop_seconds = clock() - t_loop
    rec_pos = rec_q - offset
    _verify(api, ids, layout.labels, rec_pos[-1], rec_speed[-1], (steps - 1) * dt)
    out_timings = {"loop": loop_seconds, **(spent if timings else {})}
    if single:
        p = layout.prepared[0]
        return [Trajectory(step_length=dt, time=np.arange(steps) * dt, leader_speed=rec_speed[:, 0].copy(),
                           leader_accel=al_rows[0], leader_pos=rec_pos[:, 0].copy(),
                           follower_names=tuple(p.names), speed=rec_speed[:, 1:].copy(),
                           accel=rec_accel[:, 1:].copy(), gap=rec_gap, pos=rec_pos[:, 1:].copy(),
                           collisions=tuple(c for _, c in collisions), timings=out_timings)]
    out = []
    for r, (p, col, al_row, fr) in enumerate(zip(layout.prepared, layout.lead_cols.tolist(), al_rows,
                                                 layout.follower_range)):
        rows, cols = p.speeds.size, slice(col + 1, col + 1 + len(p.names))
        out.append(Trajectory(step_length=dt, time=np.arange(rows) * dt, leader_speed=rec_speed[:rows, col].copy(),
                              leader_accel=al_row, leader_pos=rec_pos[:rows, col].copy(),
                              follower_names=tuple(p.names), speed=rec_speed[:rows, cols].copy(),
                              accel=rec_accel[:rows, cols].copy(), gap=rec_gap[:rows, fr].copy(),
                              pos=rec_pos[:rows, cols].copy(),
                              collisions=tuple(c for run, c in collisions if run == r), timings=out_timings))
    return out


def _fast_calls(api) -> dict[str, Any]:
    """The per-step calls. For libsumo, its raw SWIG functions: the Python wrappers add a
    frame per call (~30% of a setSpeed) and ``simulationStep``'s step-listener dispatch,
    which this engine does not use."""
    raw = getattr(getattr(api, "libsumo", None), "_libsumo", None)
    if raw is not None and hasattr(raw, "vehicle_setSpeed"):
        return {"set_speed": raw.vehicle_setSpeed, "step": raw.simulation_step,
                "colliding": raw.simulation_getCollidingVehiclesNumber,
                "teleports": raw.simulation_getStartingTeleportNumber,
                "arrived": raw.simulation_getArrivedNumber}
    return {"set_speed": api.vehicle.setSpeed, "step": api.simulationStep,
            "colliding": api.simulation.getCollidingVehiclesNumber,
            "teleports": api.simulation.getStartingTeleportNumber,
            "arrived": api.simulation.getArrivedNumber}


def _binds(ctrl: Controller) -> bool:
    """Whether ``ctrl`` drives through its own ``bind(gap, speed, accel, dt)`` fast path.

    It must have one, and its ``command`` must be the one that ``bind`` mirrors: a subclass
    that overrides ``command`` (a wrapper, a test probe) or sets ``bind = None`` takes the
    generic checked path.
    """
    cls = type(ctrl)
    if not callable(getattr(cls, "bind", None)):
        return False
    owner = next(c for c in cls.__mro__ if "bind" in c.__dict__)
    return getattr(cls, "command", None) is getattr(owner, "command", None)


def _stepper(ctrl: Controller, ix: np.ndarray | None, own, ahead, labels: list[str], rec_gap: np.ndarray,
             rec_speed: np.ndarray, rec_accel: np.ndarray, dt: float):
    """advance(k) for any controller: its FollowerState of row k, its command checked, row k+1 written.

    ``ix``: its followers (indices of the follower list; None: all); ``own``/``ahead``: their
    columns and their predecessors' in the records.
    """
    trusted = isinstance(ctrl, LinearACC)  # outputs finite speeds >= 0 by construction
    names = labels if ix is None else [labels[i] for i in ix.tolist()]

    def advance(k: int) -> None:
        t = k * dt
        st = _state(t, rec_gap[k], rec_speed[k], rec_accel[k], ix, own, ahead)
        cmd = ctrl.command(st, dt)
        if trusted:
            a_ctrl = ctrl.accel
        else:
            cmd = _checked_command(cmd, st, names, t)
            a_ctrl = getattr(ctrl, "accel", None)
            if a_ctrl is None or np.shape(a_ctrl) != cmd.shape:
                a_ctrl = (cmd - st.speed) / dt
        rec_speed[k + 1, own] = cmd
        rec_accel[k + 1, own] = a_ctrl

    return advance


def _checked_command(cmd: Any, st: FollowerState, names: list[str], t: float) -> np.ndarray:
    """A foreign controller's speeds as a float array of the right shape, finite, clipped at 0
    (``names``: its followers', in order)."""
    out = np.asarray(cmd, dtype=float)
    if out.shape != st.speed.shape or not np.isfinite(out).all():
        bad = names[0]
        if out.shape == st.speed.shape:
            bad = names[int(np.flatnonzero(~np.isfinite(out))[0])]
        raise SimulationError(f"controller of follower {bad!r} returned speeds of shape {out.shape} "
                              f"(want {st.speed.shape}) or non-finite values at t={t:.2f} s")
    if out.size and out.max() > LANE_SPEED:
        j = int(np.argmax(out))
        raise SimulationError(f"controller of follower {names[j]!r} commanded {out[j]:.1f} m/s at t={t:.2f} s, "
                              f"above the road's {LANE_SPEED} m/s")
    return np.maximum(out, 0.0)  # a vehicle cannot reverse


def _state(t: float, gap: np.ndarray, speed: np.ndarray, accel: np.ndarray, ix: np.ndarray | None,
           own, ahead) -> FollowerState:
    """FollowerState of the followers ``ix`` (None: all) from one row of the records; ``own``/``ahead``
    their columns and their predecessors' (slices give views, positional: cheapest on the hot path)."""
    return FollowerState(t, gap if ix is None else gap[ix], speed[own], accel[own], speed[ahead], accel[ahead])


def _collisions(sim, follower_of: dict[str, int], layout: _Layout, gap, k: int, dt: float, ends: list[int],
                before: set[str], records: list, on_collision: str) -> set[str]:
    """Record collision onsets reported by SUMO at row ``k``; raise on the first if asked to.

    A platoon's collisions after its last row (it is shorter than the session) are not its.
    """
    now: set[str] = set()
    t = k * dt
    for c in sim.getCollisions():
        j = follower_of.get(c.collider)
        if j is None:  # a leader, or not ours
            continue
        r = int(layout.run_of[j])
        if k > ends[r]:
            continue
        now.add(c.collider)
        if c.collider in before:
            continue
        first = layout.follower_range[r].start
        names = layout.prepared[r].names
        victim = follower_of.get(c.victim)
        leader = "leader" if victim is None else names[victim - first]
        rec = CollisionRecord(vehicle=names[j - first], leader=leader, time=round(t, 9), gap=float(gap[j]))
        if on_collision == "raise":
            where = "" if layout.single else f" (platoon {r})"
            raise SimulationError(f"collision: follower {rec.vehicle!r} ran into {rec.leader!r} at "
                                  f"t={rec.time:.2f} s, gap {rec.gap:.3f} m{where}")
        records.append((r, rec))
    return now


def _verify(api, ids, labels, pos, speed, t) -> None:
    """SUMO's lane positions and speeds must equal the engine's."""
    get_pos, get_speed = api.vehicle.getLanePosition, api.vehicle.getSpeed
    sumo_pos = np.fromiter(map(get_pos, ids), float, len(ids))
    sumo_speed = np.fromiter(map(get_speed, ids), float, len(ids))
    dp = np.abs(sumo_pos - pos)
    dv = np.abs(sumo_speed - speed)
    if dp.max() > POSITION_TOLERANCE or dv.max() > SPEED_TOLERANCE:
        i = int(np.argmax(dp / POSITION_TOLERANCE + dv / SPEED_TOLERANCE))
        raise SimulationError(f"SUMO diverged from the commanded motion: vehicle {labels[i]!r} at t={t:.2f} s: "
                              f"SUMO pos {sumo_pos[i]:.6f} m speed {sumo_speed[i]:.9f} m/s, "
                              f"engine pos {pos[i]:.6f} m speed {speed[i]:.9f} m/s")
