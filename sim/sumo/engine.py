"""One SUMO session driving platoons behind leader profiles with any controllers: a leader driven through a
speed profile and a platoon of controlled followers (:func:`simulate`), or several such platoons side by
side, each on its own road (:func:`simulate_platoons`).

The session and its step loop are :mod:`sim.sumo.session` and :mod:`sim.sumo.loop` (the loop the
batched harness :mod:`sim.sumo.batch` steps too: timing, speed mode, the trapezoid bookkeeping and the
state checks are documented there); this module puts the followers' controllers into that loop.

Platoon: follower i follows follower i−1 (follower 0 the leader). A controller sees its
predecessor's speed and acceleration at the start of the step and holds that acceleration
over the step (a sampled-data controller); the gap it sees next step is SUMO's. A controller
object that drives several followers (of one platoon or of several) is called once a step with
all of their states, so it can step many models as one computation.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from sim.config.arguments import ArgumentError
from sim.sumo.controllers import Controller, FollowerState, LinearACC
from sim.sumo.loop import Layout, Placed, Records, commanded_vtypes, drive, insert, place
from sim.sumo.network import LANE_SPEED, sumo_binary
from sim.sumo.session import Session, SimulationError, sumo_api, sumo_command
from sim.sumo.trajectory import Collision, Trajectory

__all__ = ["Follower", "Platoon", "simulate", "simulate_platoons", "Trajectory", "Collision", "SimulationError"]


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


def _prepare(platoon: Platoon, dt: float) -> Placed:
    """The platoon checked (before SUMO starts) and placed on its road."""
    vl = _check_leader(platoon.leader_speeds)
    followers = platoon.followers
    if not followers:
        raise ValueError("simulate needs at least one follower")
    names = [f.name for f in followers]
    if len(set(names)) != len(names):
        raise ValueError(f"follower names must be unique, got {names}")
    lengths = np.array([platoon.leader_length] + [f.length for f in followers], dtype=float)
    speeds0 = _initial_speeds(followers, float(vl[0]))
    accels0 = _initial_accels(followers)
    gaps0 = _initial_gaps(followers, speeds0)
    if vl.max() > LANE_SPEED:
        raise ValueError(f"leader speed {vl.max()} m/s exceeds the road's {LANE_SPEED} m/s")
    return place(vl, names, lengths, gaps0, speeds0, accels0, dt)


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
        placed = [_prepare(platoons[0], dt)]
    else:
        placed = []
        for r, platoon in enumerate(platoons):
            try:
                placed.append(_prepare(platoon, dt))
            except ValueError as exc:
                raise ValueError(f"platoon {r}: {exc}") from None
    layout = Layout(placed, dt)
    followers = [f for platoon in platoons for f in platoon.followers]
    api = sumo_api(backend, gui)
    binary = sumo_binary("sumo-gui" if gui else "sumo")
    cmd = sumo_command(binary, ["--net-file", str(layout.network())], step_length=dt, seed=seed)
    if gui:
        cmd += ["--start", "true", "--quit-on-end", "true", "--delay", str(gui_delay_ms)]
        if os.name == "posix" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise SimulationError("sumo-gui needs a display, and neither DISPLAY nor WAYLAND_DISPLAY is set")
    session = Session(api, backend, cmd, name=binary)
    with session.run("the run"):
        types = commanded_vtypes(api, layout.lengths, dt)
        insert(session, layout, [types[x] for x in layout.lengths.tolist()], [True] * len(layout.ids))
        return drive(session, layout, lambda rec: _controllers(followers, layout, rec), on_collision=on_collision,
                     verify_every=verify_every, phases=timings)


def _controllers(followers: Sequence[Follower], layout: Layout, rec: Records):
    """Reset every controller at row 0 (a controller with its own ``accel`` rewrites its followers' row-0
    accelerations) and return ``advance(k)``: one advance per controller, each reading row k of the records and
    writing its followers' row k+1. A controller driving the whole single platoon that has a ``bind()`` fast
    path (LinearACC, the learned controller) writes the records directly: the same numbers as ``command()``,
    ~5 µs a step cheaper at N=10 (see LinearACC.bind)."""
    fol, pred, dt = layout.fol, layout.pred, layout.dt
    groups = [(ctrl, ix, *((fol, pred) if ix is None else (layout.fol_cols[ix], layout.pred_cols[ix])))
              for ctrl, ix in _groups(followers)]
    for ctrl, ix, own, ahead in groups:
        st = _state(0.0, rec.gap[0], rec.speed[0], rec.accel[0], ix, own, ahead)
        ctrl.reset(st)
        a0 = getattr(ctrl, "accel", None)
        if a0 is not None and np.shape(a0) == st.speed.shape:
            rec.accel[0, own] = a0
    labels = layout.follower_labels
    steppers = [ctrl.bind(rec.gap, rec.speed, rec.accel, dt) if layout.single and ix is None and _binds(ctrl)
                else _stepper(ctrl, ix, own, ahead, labels, rec.gap, rec.speed, rec.accel, dt)
                for ctrl, ix, own, ahead in groups]
    return steppers[0] if len(steppers) == 1 else lambda k: [adv(k) for adv in steppers]


def _groups(followers: Sequence[Follower]) -> list[tuple[Controller, np.ndarray | None]]:
    """(controller, follower indices) per distinct controller object; indices None = all, in order."""
    by_id: dict[int, tuple[Controller, list[int]]] = {}
    for i, f in enumerate(followers):
        by_id.setdefault(id(f.controller), (f.controller, []))[1].append(i)
    groups = [(c, np.asarray(ix)) for c, ix in by_id.values()]
    if len(groups) == 1:
        return [(groups[0][0], None)]
    return groups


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
