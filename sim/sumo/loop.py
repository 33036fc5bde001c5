"""The step loop of commanded platoons: every run behind a leader profile, one SUMO session, one loop.

:func:`sim.sumo.engine.simulate` (any controller) and :func:`sim.sumo.batch.run_batch` (Eq. 1-2
classes stepped as one matrix product, SUMO's native models) both place their platoons here
(:func:`place`, :class:`Layout`), insert them (:func:`insert`) and step them with :func:`drive`;
they differ only in how a follower's next speed is found (the ``advance`` they hand in) and in
which followers SUMO steps itself (``read_back``).

Timing (SUMO 1.28, ``--step-method.ballistic``, :func:`sim.sumo.session.sumo_command`): every
vehicle is inserted in a first ``simulationStep`` (row 0, t = 0: the insertion state). In each
later step the loop asks for the speeds the commanded followers must have at the end of the
step, sends them (and each leader's profile speed) with ``setSpeed`` before ``simulationStep()``,
and SUMO moves each vehicle by dt·(v_old + v_new)/2. Speed mode 32 (SUMO's "all checks off": no
safe-speed, accel, decel or right-of-way checks) makes SUMO execute the commanded speeds exactly;
mode 0 behaves the same on this junction-free road, while the default 31 overrides a follower
that closes in (its safe speed brakes harder than commanded). The commanded vTypes' accel/decel/
emergencyDecel (1000 m/s²) and max speed (70 m/s) never clamp a command. Collisions are polled
every step (an onset is a follower newly overlapping the vehicle ahead), teleports are off.

The loop keeps each vehicle's position by the same trapezoid update, on q = pos + Σ lengths
ahead (then gap_i = q_{i−1} − q_i in one subtraction), so it reads nothing of SUMO's state back on
the hot path but the followers SUMO steps: every ``verify_every`` steps, at every run's last row
and at the end it compares SUMO's positions and speeds of the commanded vehicles with its own
(:meth:`sim.sumo.session.Session.verify`) and fails on any divergence; positions accumulate, so a
divergence persists until a check sees it. The trajectories' numbers are therefore the loop's,
equal to SUMO's to that tolerance.

Several runs: each on its own road (edge ``e<r>`` of one network of parallel, unconnected roads),
lane positions from 0 on every road, so a run's numbers (positions included) are those it gets
alone. A shorter run's leader holds its last speed to the end of the longest and its trajectory
is cropped to its own rows (later steps cannot change earlier ones; collisions after its end are
not its).
"""
from __future__ import annotations

import collections
import time as _time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.sumo.network import EDGE_ID, LANE_SPEED, road_network, roads_network
from sim.sumo.session import Onsets, Session, SimulationError
from sim.sumo.trajectory import Collision, Trajectory

ROAD_MARGIN = 50.0  # m of road kept behind the last follower and ahead of the leader's end point
WIDE_LIMIT = 1000.0  # m/s² for vType accel/decel/emergencyDecel: never clamps a command
LEADER_ID = "L"
PHASES = ("controller", "set_speed", "sumo_step", "bookkeeping", "checks")  # where a step's time goes (phases=True)


@dataclass
class Placed:
    """A platoon placed on its road: leader speeds (T,) m/s, follower names, lengths (n+1,) m (leader first),
    initial speeds (n+1,) m/s and follower accelerations (n,) m/s², front-bumper positions (n+1,) m at t = 0,
    and the road it needs (m)."""

    speeds: np.ndarray
    names: list[str]
    lengths: np.ndarray
    speeds0: np.ndarray
    accels0: np.ndarray
    pos: np.ndarray
    road: float


def place(speeds: np.ndarray, names: list[str], lengths: np.ndarray, gaps0: Sequence[float], speeds0: np.ndarray,
          accels0: np.ndarray, dt: float) -> Placed:
    """The platoon behind leader ``speeds`` with the initial bumper-to-bumper ``gaps0`` (m): the last follower
    starts :data:`ROAD_MARGIN` + its length from the road's start, each vehicle ahead its gap and length further."""
    n = len(names)
    pos = np.empty(n + 1)
    pos[n] = ROAD_MARGIN + lengths[n]
    for i in range(n - 1, -1, -1):
        pos[i] = pos[i + 1] + gaps0[i] + lengths[i]
    leader_distance = float(np.sum(speeds[:-1] + speeds[1:]) * dt / 2)
    return Placed(speeds, names, lengths, speeds0, accels0, pos, pos[0] + leader_distance + ROAD_MARGIN)


class Layout:
    """The flat vehicle layout of one session: per run its leader, then its followers.

    ``run_labels`` None: the engine's platoons. One keeps the single-run layout (road ``road``,
    ids ``L``, ``0``..``n-1``; the vehicle ahead of follower i is column i, so its columns are
    slices, views without copies); several put each on road ``e<r>`` (ids ``L<r>``, ``<r>.<i>``)
    and index their columns, a message naming "platoon r". Given ``run_labels`` (one a run, what
    messages name it by) every run is on its own road ``e<r>``, even one; ``ids`` (default the
    several-platoon ids) are the SUMO vehicle ids in layout order.
    """

    def __init__(self, placed: list[Placed], dt: float, run_labels: Sequence[str] | None = None,
                 ids: Sequence[str] | None = None):
        self.placed = placed
        self.dt = dt
        self.single = run_labels is None and len(placed) == 1
        self.run_labels = list(run_labels) if run_labels is not None else [f"platoon {r}" for r in range(len(placed))]
        self.steps = max(p.speeds.size for p in placed)
        lead, fol, pred, run_of = [], [], [], []
        default_ids, labels, routes, follower_labels = [], [], [], []
        for r, p in enumerate(placed):
            base = len(default_ids)
            lead.append(base)
            default_ids.append(LEADER_ID if self.single else f"{LEADER_ID}{r}")
            labels.append("leader" if self.single else f"leader of {self.run_labels[r]}")
            for i, name in enumerate(p.names):
                fol.append(base + 1 + i)
                pred.append(base + i)
                run_of.append(r)
                default_ids.append(str(i) if self.single else f"{r}.{i}")
                labels.append(name if self.single else f"{name} ({self.run_labels[r]})")
                follower_labels.append(labels[-1])
            routes += ["r" if self.single else f"r{r}"] * (len(p.names) + 1)
        self.lead_cols, self.fol_cols, self.pred_cols = map(np.asarray, (lead, fol, pred))
        self.run_of = np.asarray(run_of)
        self.ids = list(ids) if ids is not None else default_ids
        self.labels, self.routes, self.follower_labels = labels, routes, follower_labels
        self.edges = {"r": EDGE_ID} if self.single else {f"r{r}": f"e{r}" for r in range(len(placed))}
        self.lengths = np.concatenate([p.lengths for p in placed])
        self.speeds0 = np.concatenate([p.speeds0 for p in placed])
        self.accels0 = np.concatenate([p.accels0 for p in placed])
        self.pos = np.concatenate([p.pos for p in placed])
        # the q = pos + Σ lengths ahead offsets, per run
        self.offset = np.concatenate([np.concatenate([[0.0], np.cumsum(p.lengths[:-1])]) for p in placed])
        # a follower's columns and its predecessor's: slices for one platoon
        self.fol = slice(1, None) if self.single else self.fol_cols
        self.pred = slice(None, -1) if self.single else self.pred_cols
        self.follower_range = []  # run r's followers: a slice of the follower list
        start = 0
        for p in placed:
            self.follower_range.append(slice(start, start + len(p.names)))
            start += len(p.names)

    def network(self) -> Path:
        """The cached SUMO network the runs need: one road, or one road a run long enough for the longest."""
        if self.single:
            return road_network(self.placed[0].road)
        return roads_network(len(self.placed), max(p.road + float(p.speeds[-1]) * self.dt * (self.steps - p.speeds.size)
                                                   for p in self.placed))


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


def insert(session: Session, layout: Layout, type_of: Sequence[str], commanded: Sequence[bool]) -> None:
    """Add every vehicle of ``layout`` (vType ``type_of[g]``) at its place and initial speed, step SUMO once
    (t = 0) and hand the ``commanded`` ones to drivefed (speed mode 32); no vehicle changes lanes."""
    api = session.api
    for route, edge in layout.edges.items():
        api.route.add(route, [edge])
    for vid, route, vtype, p, v0 in zip(layout.ids, layout.routes, type_of, layout.pos.tolist(),
                                        layout.speeds0.tolist()):
        api.vehicle.add(vid, route, typeID=vtype, depart="now", departLane="0", departPos=repr(p),
                        departSpeed=repr(v0))
    session.step(0.0)
    present = set(api.vehicle.getIDList())
    missing = [label for vid, label in zip(layout.ids, layout.labels) if vid not in present]
    if missing:
        raise SimulationError(f"SUMO did not insert vehicle(s) {missing[:5]} at t=0 s: the initial gap must be "
                              f"at least speed × step length (SUMO's insertion safety check)")
    for vid, mine in zip(layout.ids, commanded):
        if mine:
            api.vehicle.setSpeedMode(vid, 32)
        api.vehicle.setLaneChangeMode(vid, 0)


@dataclass
class Records:
    """The loop's record arrays, row k at t_k: speed, acceleration and q = pos + Σ lengths ahead of every vehicle
    (T, vehicles), the gap of every follower (T, followers). Each row is written once, then only read (a
    controller may keep views of it)."""

    speed: np.ndarray
    accel: np.ndarray
    q: np.ndarray
    gap: np.ndarray


def drive(session: Session, layout: Layout, start: Callable[[Records], Callable[[int], None]], *,
          on_collision: str = "raise", verify_every: int = 10, phases: bool = False,
          read_back: Callable[[Records, int], None] | None = None, commanded: np.ndarray | None = None
          ) -> list[Trajectory]:
    """Step every run of ``layout`` (inserted, :func:`insert`) to its end; one :class:`Trajectory` a run.

    ``start(records)``, called once row 0 holds the insertion state, returns ``advance(k)``, which
    reads row k and writes the commanded followers' speeds and accelerations of row k+1 (their
    controllers reset at row 0, which they may rewrite). ``read_back(records, k)``: the followers SUMO
    steps, read into row k after SUMO's step (their speed, acceleration and q). ``commanded``: the
    columns whose speed is set (default every vehicle). ``on_collision``: "raise" fails with
    :class:`SimulationError` at the first onset, "record" lists every onset in the trajectories.
    ``verify_every``: steps between state checks (0: at the runs' ends only). ``phases``: time the
    step's parts too (``Trajectory.timings``: "loop", "loop_cpu", s, and :data:`PHASES`).
    """
    if on_collision not in ("raise", "record"):
        raise ValueError(f"on_collision must be 'raise' or 'record', got {on_collision!r}")
    dt, steps, single = layout.dt, layout.steps, layout.single
    n, ids = layout.fol_cols.size, layout.ids
    cmd_ids = ids if commanded is None else [ids[g] for g in commanded.tolist()]
    cmd_labels = layout.labels if commanded is None else [layout.labels[g] for g in commanded.tolist()]
    verify = session.verify

    def check(pos: np.ndarray, speed: np.ndarray, t: float) -> None:
        if commanded is None:
            verify(ids, layout.labels, pos, speed, t)
        else:
            verify(cmd_ids, cmd_labels, pos[commanded], speed[commanded], t)

    check(layout.pos, layout.speeds0, 0.0)
    offset, fol, pred = layout.offset, layout.fol, layout.pred
    width = offset.size
    al_rows = []
    for p in layout.placed:  # leader acceleration logged in row k: over [t_k, t_k+1]
        al = np.diff(p.speeds) / dt
        al_rows.append(np.append(al, al[-1]))
    # zeros: a column SUMO steps is read back after the position update of its step, which sums every column
    rec = Records(speed=np.zeros((steps, width)), accel=np.zeros((steps, width)), q=np.empty((steps, width)),
                  gap=np.empty((steps, n)))
    rec_speed, rec_accel, rec_q, rec_gap = rec.speed, rec.accel, rec.q, rec.gap
    rec_speed[0] = layout.speeds0
    rec_accel[0, fol] = layout.accels0
    for col, p, al_row in zip(layout.lead_cols.tolist(), layout.placed, al_rows):
        # the leaders' columns are known up front: no per-step writes (a shorter one holds its last speed)
        rec_speed[:, col] = p.speeds[-1]
        rec_speed[:p.speeds.size, col] = p.speeds
        rec_accel[:, col] = 0.0
        rec_accel[:p.speeds.size, col] = al_row
    rec_q[0] = layout.pos + offset
    if read_back is not None:
        read_back(rec, 0)
    np.subtract(rec_q[0, pred], rec_q[0, fol], out=rec_gap[0])
    advance = start(rec)

    # The bookkeeping's ufuncs take out positionally and multiply by an array, not a Python
    # float (measured, n = 10: ~0.2 µs less per call each; the same products bit for bit)
    half_dt = np.full(width, dt / 2)
    trapezoid = np.empty(width)
    q_front, q_back = (rec_q[:, :-1], rec_q[:, 1:]) if single else (None, None)  # gap row k = q_front[k] − q_back[k]
    add, multiply, subtract = np.add, np.multiply, np.subtract
    collisions: list[tuple[int, Collision]] = []
    onsets = Onsets()
    set_speed, step = session.set_speed, session.step
    n_colliding, n_teleports, n_arrived = session.colliding, session.teleports, session.arrived
    sim = session.api.simulation
    sink = collections.deque(maxlen=0)
    label = dict(zip(ids, layout.labels))
    follower_of = {vid: j for j, vid in enumerate(ids[c] for c in layout.fol_cols.tolist())}
    ends = [p.speeds.size - 1 for p in layout.placed]  # each run's last row
    clock = _time.perf_counter
    spent = dict.fromkeys(PHASES, 0.0)
    verify_at = set(range(verify_every, steps, verify_every)) if verify_every else set()
    if not single:
        verify_at |= set(ends)
    verify_at.discard(steps - 1)  # checked after the loop
    speed, q = rec_speed[0], rec_q[0]
    t_loop, cpu_loop = clock(), _time.process_time()

    for k in range(steps - 1):
        k1 = k + 1
        if phases:
            t0 = clock()
        advance(k)
        new_speed = rec_speed[k1]
        if phases:
            t1 = clock()
            spent["controller"] += t1 - t0
        if commanded is None:  # every leader (its profile speed) and follower
            sink.extend(map(set_speed, ids, new_speed.tolist()))
        else:
            sink.extend(map(set_speed, cmd_ids, new_speed[commanded].tolist()))
        if phases:
            t2 = clock()
            spent["set_speed"] += t2 - t1
        step(0.0)
        if phases:
            t3 = clock()
            spent["sumo_step"] += t3 - t2
        # SUMO's ballistic update, x += dt·(v_old + v_new)/2
        add(speed, new_speed, trapezoid)
        multiply(trapezoid, half_dt, trapezoid)
        q_old, q = q, rec_q[k1]
        add(q_old, trapezoid, q)
        if read_back is not None:
            read_back(rec, k1)
        if single:
            subtract(q_front[k1], q_back[k1], rec_gap[k1])
        else:
            subtract(q[pred], q[fol], rec_gap[k1])
        speed = new_speed
        if phases:
            t4 = clock()
            spent["bookkeeping"] += t4 - t3
        if n_colliding():
            _collisions(session, follower_of, layout, rec_gap[k1], k1, ends, onsets, collisions, on_collision)
        elif onsets.before:
            onsets.new(())
        if n_teleports():
            gaps = {label[v]: round(float(rec_gap[k1, follower_of[v]]), 3)
                    for v in sim.getStartingTeleportIDList() if v in follower_of}
            raise SimulationError(f"SUMO teleported vehicle(s) at t={k1 * dt:.2f} s (vehicle: gap m): {gaps}")
        if n_arrived():
            who = [label[v] for v in sim.getArrivedIDList()]
            raise SimulationError(f"vehicle(s) {who} reached the end of the road at t={k1 * dt:.2f} s "
                                  f"(a follower overtook its leader?)")
        if k1 in verify_at:
            check(q - offset, new_speed, k1 * dt)
        if phases:
            spent["checks"] += clock() - t4
    timings = {"loop": clock() - t_loop, "loop_cpu": _time.process_time() - cpu_loop, **(spent if phases else {})}
    rec_pos = rec_q - offset
    check(rec_pos[-1], rec_speed[-1], (steps - 1) * dt)
    return _trajectories(layout, rec, rec_pos, al_rows, collisions, timings)


def _trajectories(layout: Layout, rec: Records, rec_pos: np.ndarray, al_rows: list[np.ndarray],
                  collisions: list[tuple[int, Collision]], timings: dict[str, float]) -> list[Trajectory]:
    """One trajectory a run, cropped to its own rows, its followers' arrays (T, n)."""
    dt, steps = layout.dt, layout.steps
    if layout.single:
        p = layout.placed[0]
        return [Trajectory(step_length=dt, time=np.arange(steps) * dt, leader_speed=rec.speed[:, 0].copy(),
                           leader_accel=al_rows[0], leader_pos=rec_pos[:, 0].copy(),
                           follower_names=tuple(p.names), speed=rec.speed[:, 1:].copy(),
                           accel=rec.accel[:, 1:].copy(), gap=rec.gap, pos=rec_pos[:, 1:].copy(),
                           collisions=tuple(c for _, c in collisions), timings=timings)]
    out = []
    for r, (p, col, al_row, fr) in enumerate(zip(layout.placed, layout.lead_cols.tolist(), al_rows,
                                                 layout.follower_range)):
        rows, cols = p.speeds.size, slice(col + 1, col + 1 + len(p.names))
        out.append(Trajectory(step_length=dt, time=np.arange(rows) * dt, leader_speed=rec.speed[:rows, col].copy(),
                              leader_accel=al_row, leader_pos=rec_pos[:rows, col].copy(),
                              follower_names=tuple(p.names), speed=rec.speed[:rows, cols].copy(),
                              accel=rec.accel[:rows, cols].copy(), gap=rec.gap[:rows, fr].copy(),
                              pos=rec_pos[:rows, cols].copy(),
                              collisions=tuple(c for run, c in collisions if run == r), timings=timings))
    return out


def _collisions(session: Session, follower_of: dict[str, int], layout: Layout, gap: np.ndarray, k: int,
                ends: list[int], onsets: Onsets, records: list, on_collision: str) -> None:
    """Record the collision onsets SUMO reported at row ``k`` (a follower newly overlapping the vehicle ahead);
    raise on the first if asked to. A run's collisions after its last row (it is shorter than the session)
    are not its."""
    reports = []
    for c in session.collisions():
        j = follower_of.get(c.collider)
        if j is None:  # a leader, or not ours
            continue
        r = int(layout.run_of[j])
        if k > ends[r]:
            continue
        reports.append((c, j, r))
    fresh = set(onsets.new(c.collider for c, _, _ in reports))  # every report of a fresh collider is an onset
    t = k * layout.dt
    for c, j, r in reports:
        if c.collider not in fresh:
            continue
        first = layout.follower_range[r].start
        names = layout.placed[r].names
        victim = follower_of.get(c.victim)
        leader = "leader" if victim is None else names[victim - first]
        rec = Collision(vehicle=names[j - first], leader=leader, time=round(t, 9), gap=float(gap[j]))
        if on_collision == "raise":
            where = "" if layout.single else f" ({layout.run_labels[r]})"
            raise SimulationError(f"collision: follower {rec.vehicle!r} ran into {rec.leader!r} at "
                                  f"t={rec.time:.2f} s, gap {rec.gap:.3f} m{where}")
        records.append((r, rec))
