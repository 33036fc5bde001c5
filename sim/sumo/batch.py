"""Many independent runs in one SUMO instance: the batched harness behind dataset sweeps.

A *run* is one leader (driven through its speed profile) and a platoon of k ≥ 1
followers behind it; a batch puts every run on its own road (edge ``e<i>`` of one
network of parallel, unconnected roads) in one SUMO instance, so SUMO's and Python's
per-step fixed cost is shared by all of them while the runs cannot interact. Lane
positions start at 0 on every road, so a run's numbers (positions included) are those of
:func:`sim.sumo.engine.simulate` with the same leader and followers, bit for bit:

- the same SUMO options (ballistic update, speed mode 32 for commanded vehicles,
  collisions on, teleports off) and the same insertion layout and vTypes;
- Eq. 1-2 followers (:class:`~sim.config.experiment.VehicleClass`) advance by the exact maps of
  :class:`~sim.sumo.controllers.LinearACC` (its ``bind`` rows), one stacked ``np.matmul`` for
  every follower of every class (each follower its own matrix: the same BLAS call per
  follower as the single-run engine, measured bit-identical), RK4 sub-steps via the
  class's own ``LinearACC._rk4`` where they saturate, sensor noise pre-drawn from the
  pair's generator in the engine's order;
- the engine's trapezoid bookkeeping q_{k+1} = q_k + (v_k + v_{k+1})·dt/2 on
  q = pos + Σ lengths ahead, gap = q_pred − q.

Native followers (:class:`~sim.sumo.native.NativeClass`) are stepped by SUMO: their speed,
acceleration and lane position are read back every step (so a controlled follower behind
one sees SUMO's state). The periodic state check compares SUMO's positions and speeds of
the commanded vehicles with the engine's every ``verify_every`` steps, at every run's
last row and at the end (1e-6 m, 1e-9 m/s); positions accumulate, so a divergence
persists until a check sees it. Runs shorter than the batch hold their leader's last
speed to the end of the batch and are cropped to their own rows (the last row's
leader_accel repeats the one before, as in the engine).
"""
from __future__ import annotations

import collections
import os
import tempfile
import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import sumo

from sim.config.experiment import VehicleClass
from sim.sumo.controllers import FollowerState, LinearACC
from sim.sumo.engine import (POSITION_TOLERANCE, ROAD_MARGIN, SPEED_TOLERANCE, SimulationError, Trajectory, close_sumo,
                             commanded_vtypes, start_sumo, sumo_api)
from sim.sumo.native import NativeClass
from sim.sumo.network import LANE_SPEED, roads_network, sumo_binary

LEADER_LENGTH = 5.0  # m
SUMO_DEFAULT_DECEL = 4.5  # m/s², SUMO's passenger-car decel: what a native follower assumes its leader can brake
SUMO_DEFAULT_EMERGENCY_DECEL = 9.0  # m/s²


@dataclass(frozen=True)
class Member:
    """One follower of a run: its name, class (Eq. 1-2 or native), noise seed and length (m)."""

    name: str
    vehicle_class: VehicleClass | NativeClass
    seed: int = 0
    length: float = 5.0


@dataclass(frozen=True)
class Run:
    """One leader profile (m/s at t_k = k·dt) and the platoon behind it, first follower first."""

    key: str
    leader_speeds: np.ndarray = field(compare=False)
    members: tuple[Member, ...]

    @property
    def stochastic(self) -> bool:
        return any(isinstance(m.vehicle_class, NativeClass) and m.vehicle_class.stochastic for m in self.members)


def _noise_bias(vc: VehicleClass, seed: int, draws: int, total: int) -> np.ndarray:
    """LinearACC's per-step noise term for ``draws`` steps (zeros after), drawn in its order."""
    out = np.zeros(total)
    if not (vc.noise_gap > 0 or vc.noise_speed > 0) or draws <= 0:
        return out
    scales = ([vc.noise_gap] if vc.noise_gap > 0 else []) + ([vc.noise_speed] * 2 if vc.noise_speed > 0 else [])
    e = np.random.default_rng(seed).normal(0.0, np.tile(scales, draws)).reshape(draws, len(scales))
    zeros = np.zeros(draws)
    e_gap = e[:, 0] if vc.noise_gap > 0 else zeros
    e_v, e_lead = (e[:, -2], e[:, -1]) if vc.noise_speed > 0 else (zeros, zeros)
    out[:draws] = vc.k_s * e_gap - vc.k_s * vc.tau * e_v + vc.k_v * (e_lead - e_v)
    return out


def run_batch(runs: Sequence[Run], *, step_length: float, backend: str = "libsumo", verify_every: int = 10,
              record: bool = True, fcd_output: Path | None = None, seed: int | None = None,
              timings: bool = False) -> list[Trajectory]:
    """Simulate every run of ``runs`` in one SUMO instance; one :class:`Trajectory` per run.

    ``record=False`` (benchmarks) skips reading native followers back (their logged
    columns are then meaningless). ``fcd_output``: also write SUMO's FCD (precision 6).
    Collisions, teleports and arrivals raise :class:`SimulationError` naming the run.
    """
    if not runs:
        return []
    dt = float(step_length)
    lengths_t = [len(r.leader_speeds) for r in runs]
    T = max(lengths_t)
    if min(lengths_t) < 2:
        raise ValueError("every run needs at least 2 leader speeds")
    # flat vehicle layout: per run its leader, then its followers
    lead_col, fol_col, pred_col, members, run_of = [], [], [], [], []
    pos0, offset0, lengths_all, speeds_all = [], [], [], []
    for ri, run in enumerate(runs):
        vl = np.asarray(run.leader_speeds, dtype=float)
        if not np.isfinite(vl).all() or vl.min() < 0 or vl.max() > LANE_SPEED:
            raise ValueError(f"run {run.key}: leader speeds must be finite, >= 0 and <= {LANE_SPEED} m/s")
        n = len(run.members)
        lengths = np.array([LEADER_LENGTH] + [m.length for m in run.members], dtype=float)
        v0 = float(vl[0])
        gaps0 = np.asarray([m.vehicle_class.initial_gap(v0) if isinstance(m.vehicle_class, NativeClass)
                            else float(LinearACC(m.vehicle_class).equilibrium_gap(v0)) for m in run.members])
        pos = np.empty(n + 1)  # exactly as sim.sumo.engine.simulate places a platoon
        pos[n] = ROAD_MARGIN + lengths[n]
        for i in range(n - 1, -1, -1):
            pos[i] = pos[i + 1] + gaps0[i] + lengths[i]
        offset = np.concatenate([[0.0], np.cumsum(lengths[:-1])])
        base = len(pos0)
        lead_col.append(base)
        for i, m in enumerate(run.members):
            fol_col.append(base + 1 + i)
            pred_col.append(base + i)
            members.append(m)
            run_of.append(ri)
        pos0.extend(pos.tolist())
        offset0.extend(offset.tolist())
        lengths_all.extend(lengths.tolist())
        ext = np.concatenate([vl, np.full(T - vl.size, vl[-1])])
        speeds_all.append(ext)
    lead_col, fol_col, pred_col = map(np.asarray, (lead_col, fol_col, pred_col))
    offset = np.asarray(offset0)
    road = max(p + float(np.sum(s[:-1] + s[1:]) * dt / 2) for p, s in zip(np.asarray(pos0)[lead_col], speeds_all))
    net = roads_network(len(runs), road + ROAD_MARGIN)

    native = np.array([isinstance(m.vehicle_class, NativeClass) for m in members], dtype=bool)
    api = sumo_api(backend, False)
    cmd = [sumo_binary("sumo"), "--net-file", str(net), "--step-length", repr(dt), "--begin", "0",
           "--step-method.ballistic", "true", "--collision.action", "warn",
           "--collision.mingap-factor", "0", "--time-to-teleport", "-1",
           "--seed", str(int(runs[0].members[0].seed if seed is None else seed) % 2**31),
           "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true"]
    tmp = tempfile.TemporaryDirectory(prefix="drivefed-batch-")
    vtypes: dict[str, str] = {}
    if native.any():
        lines = []
        for m in (m for m, nat in zip(members, native) if nat):
            key = repr((m.vehicle_class, m.length))
            if key not in vtypes:
                vtypes[key] = f"n{len(vtypes)}"
                lines.append("  " + m.vehicle_class.vtype_xml(vtypes[key], m.length, LANE_SPEED))
        add = Path(tmp.name) / "native.add.xml"
        add.write_text("<additional>\n" + "\n".join(lines) + "\n</additional>\n")
        cmd += ["--additional-files", str(add)]
    if fcd_output is not None:
        cmd += ["--fcd-output", str(fcd_output), "--fcd-output.acceleration", "true", "--precision", "6"]
    os.environ.setdefault("SUMO_HOME", sumo.SUMO_HOME)
    try:
        start_sumo(api, backend, cmd[0], cmd)  # the engine's start: SUMO's own message if it cannot start
    except SimulationError as exc:
        tmp.cleanup()
        raise SimulationError(f"SUMO failed to start ({net.name}): {exc}") from None
    errors = tuple(e for e in (getattr(api, "TraCIException", None), getattr(api, "FatalTraCIError", None))
                   if isinstance(e, type))
    try:
        return _run(api, runs, dt, T, lengths_t, np.vstack(speeds_all).T, lead_col, fol_col, pred_col, members,
                    run_of, native, np.asarray(pos0), offset, np.asarray(lengths_all), vtypes, verify_every,
                    record, timings)
    except errors as exc:
        raise SimulationError(f"SUMO failed during the batch: {exc}") from None
    finally:
        close_sumo(api)
        tmp.cleanup()


def _insert(api, runs, ids, lengths, pos, v0s, lead_col, fol_col, members, native, vtypes, dt):
    types = commanded_vtypes(api, lengths, dt)  # the engine's vTypes for commanded vehicles
    type_of = [types[x] for x in lengths.tolist()]
    for j, f in enumerate(fol_col):
        if native[j]:
            m = members[j]
            type_of[f] = vtypes[repr((m.vehicle_class, m.length))]
            p = f - 1  # the vehicle ahead of a native follower: SUMO's default decelerations, which
            if type_of[p].startswith("t"):  # its model reads as the leader's braking ability
                seen = type_of[p].replace("t", "p", 1)
                if seen not in types.values():
                    api.vehicletype.copy(type_of[p], seen)
                    api.vehicletype.setDecel(seen, SUMO_DEFAULT_DECEL)
                    api.vehicletype.setEmergencyDecel(seen, SUMO_DEFAULT_EMERGENCY_DECEL)
                    api.vehicletype.setApparentDecel(seen, SUMO_DEFAULT_DECEL)
                    types[-len(types) - 1] = seen
                type_of[p] = seen
    run_index = np.zeros(len(ids), dtype=int)
    bounds = list(lead_col) + [len(ids)]
    for ri in range(len(runs)):
        run_index[bounds[ri]:bounds[ri + 1]] = ri
        api.route.add(f"r{ri}", [f"e{ri}"])
    for g, vid in enumerate(ids):
        ri = run_index[g]
        api.vehicle.add(vid, f"r{ri}", typeID=type_of[g], depart="now", departLane="0",
                        departPos=repr(float(pos[g])), departSpeed=repr(float(v0s[ri])))
    api.simulationStep()
    present = set(api.vehicle.getIDList())
    missing = [vid for vid in ids if vid not in present]
    if missing:
        raise SimulationError(f"SUMO did not insert vehicle(s) {missing[:5]} at t=0 s (runs "
                              f"{sorted({runs[run_index[ids.index(v)]].key for v in missing[:5]})}): the initial "
                              f"gap must pass SUMO's insertion safety check")
    native_cols = set(fol_col[native].tolist())
    commanded = [vid for g, vid in enumerate(ids) if g not in native_cols]
    for vid in ids:
        api.vehicle.setLaneChangeMode(vid, 0)
    for vid in commanded:
        api.vehicle.setSpeedMode(vid, 32)
    return run_index


class _LinearGroup:
    """Every Eq. 1-2 follower with the same state size (3: no lag, 4: lag), stepped in one matmul."""

    def __init__(self, idx: np.ndarray, members, dt: float, T: int, rows: list[int]):
        self.idx = idx  # positions in the follower list
        self.ctrls: dict[VehicleClass, LinearACC] = {}
        mats = []
        for j in idx:
            vc = members[j].vehicle_class
            ctrl = self.ctrls.setdefault(vc, LinearACC(vc))
            d = ctrl._discretisation(dt)
            self.k = d.n_state
            mats.append(np.vstack([d.matrix[2], d.matrix[self.k], d.matrix[self.k + 1:]]))
        self.matrix = np.ascontiguousarray(np.stack(mats))
        n, k = len(idx), self.k
        self.z = np.zeros((n, k + 3, 1))
        self.z[:, k + 1, 0] = 1.0
        self.out = np.empty((n, self.matrix.shape[1], 1))
        self.bias = np.stack([_noise_bias(members[j].vehicle_class, members[j].seed, rows[j] - 1, T)
                              for j in idx], axis=1)  # (T, n)
        self.noisy = bool(np.any(self.bias))
        self.by_class = [(ctrl, np.flatnonzero([members[j].vehicle_class == vc for j in idx]))
                         for vc, ctrl in self.ctrls.items()]
        self.substeps = {vc: c._discretisation(dt).substeps for vc, c in self.ctrls.items()}

    def advance(self, k: int, gap_row, speed_row, accel_row, self_cols, pred_cols, dt: float):
        """Speeds and accelerations at the end of step k for this group's followers."""
        z, kk = self.z, self.k
        z[:, 0, 0] = gap_row[self.idx]
        z[:, 1, 0] = speed_row[pred_cols]
        z[:, 2, 0] = speed_row[self_cols]
        if kk == 4:
            z[:, 3, 0] = accel_row[self_cols]
        z[:, kk, 0] = accel_row[pred_cols]
        if self.noisy:
            z[:, kk + 2, 0] = self.bias[k]
        np.matmul(self.matrix, z, self.out)
        v_end, a_end = self.out[:, 0, 0].copy(), self.out[:, 1, 0].copy()
        checks = self.out[:, 2:, 0]
        sat = checks.min(axis=1) < 0.0
        if sat.any():
            for ctrl, members_ix in self.by_class:
                sel = members_ix[sat[members_ix]]
                if sel.size:
                    zz = np.ascontiguousarray(z[sel, :, 0].T)
                    v, a = ctrl._rk4(zz, self.substeps[ctrl.vehicle_class], dt, kk == 4)
                    v_end[sel] = v
                    a_end[sel] = a
        return v_end, a_end


def _run(api, runs, dt, T, lengths_t, leader_speeds, lead_col, fol_col, pred_col, members, run_of, native,
         pos0, offset, lengths, vtypes, verify_every, record, timings):
    V, F = pos0.size, fol_col.size
    ids = [f"v{g}" for g in range(V)]
    v0s = leader_speeds[0]
    run_index = _insert(api, runs, ids, lengths, pos0, v0s, lead_col, fol_col, members, native, vtypes, dt)
    rows = [lengths_t[r] for r in run_of]
    # zeros, not empty: a native follower's speed at k+1 is read from SUMO after the position update of
    # step k, which sums every column (its position is then read too); uninitialised memory there gave
    # "invalid value" warnings when it happened to hold NaN
    rec_speed = np.zeros((T, V))
    rec_accel = np.zeros((T, V))
    rec_q = np.empty((T, V))
    rec_gap = np.empty((T, F))
    rec_speed[0] = v0s[run_index]
    rec_speed[:, lead_col] = leader_speeds
    al_ext = np.diff(leader_speeds, axis=0) / dt
    rec_accel[:, lead_col] = np.vstack([al_ext, al_ext[-1:]])
    rec_q[0] = pos0 + offset
    nat_cols = fol_col[native]
    nat_ids = [ids[g] for g in nat_cols]
    raw = getattr(getattr(api, "libsumo", None), "_libsumo", None)
    if raw is not None and hasattr(raw, "vehicle_setSpeed"):
        set_speed, step = raw.vehicle_setSpeed, raw.simulation_step
        get_speed, get_pos, get_accel = raw.vehicle_getSpeed, raw.vehicle_getLanePosition, raw.vehicle_getAcceleration
        n_colliding, n_teleports, n_arrived = (raw.simulation_getCollidingVehiclesNumber,
                                               raw.simulation_getStartingTeleportNumber, raw.simulation_getArrivedNumber)
    else:
        set_speed, step = api.vehicle.setSpeed, api.simulationStep
        get_speed, get_pos, get_accel = api.vehicle.getSpeed, api.vehicle.getLanePosition, api.vehicle.getAcceleration
        n_colliding, n_teleports, n_arrived = (api.simulation.getCollidingVehiclesNumber,
                                               api.simulation.getStartingTeleportNumber, api.simulation.getArrivedNumber)

    def read_native(k: int) -> None:
        if nat_cols.size and record:
            rec_speed[k, nat_cols] = np.fromiter(map(get_speed, nat_ids), float, nat_cols.size)
            rec_accel[k, nat_cols] = np.fromiter(map(get_accel, nat_ids), float, nat_cols.size)
            rec_q[k, nat_cols] = np.fromiter(map(get_pos, nat_ids), float, nat_cols.size) + offset[nat_cols]

    read_native(0)
    np.subtract(rec_q[0, pred_col], rec_q[0, fol_col], out=rec_gap[0])
    lin = np.flatnonzero(~native)
    groups = []
    for k_state in (3, 4):
        idx = np.asarray([j for j in lin if (members[j].vehicle_class.actuator_lag > 0) == (k_state == 4)], dtype=int)
        if idx.size:
            g = _LinearGroup(idx, members, dt, T, rows)
            groups.append((g, fol_col[idx], pred_col[idx]))
    for g, cols, _ in groups:  # LinearACC.reset: a0 = the law's acceleration at the insertion state
        for ctrl, ix in g.by_class:
            j = g.idx[ix]
            st = FollowerState(0.0, rec_gap[0, j], rec_speed[0, fol_col[j]], rec_accel[0, fol_col[j]],
                               rec_speed[0, pred_col[j]], rec_accel[0, pred_col[j]])
            rec_accel[0, fol_col[j]] = ctrl.current_accel(st)
    cmd_cols = np.concatenate([lead_col, fol_col[~native]])
    cmd_ids = [ids[g] for g in cmd_cols]
    verify_at = {T - 1, *(r - 1 for r in lengths_t)}
    if verify_every:
        verify_at |= set(range(verify_every, T, verify_every))
    half_dt = np.full(V, dt / 2)
    trapezoid = np.empty(V)
    sink = collections.deque(maxlen=0)
    labels = {ids[g]: (runs[run_index[g]].key, "leader") for g in lead_col.tolist()}
    for j, g in enumerate(fol_col):
        labels[ids[g]] = (runs[run_of[j]].key, members[j].name)
    follower_of = {ids[g]: j for j, g in enumerate(fol_col)}
    clock = _time.perf_counter
    t_loop, cpu_loop = clock(), _time.process_time()
    for k in range(T - 1):
        k1 = k + 1
        for g, cols, preds in groups:
            v_end, a_end = g.advance(k, rec_gap[k], rec_speed[k], rec_accel[k], cols, preds, dt)
            rec_speed[k1, cols] = v_end
            rec_accel[k1, cols] = a_end
        sink.extend(map(set_speed, cmd_ids, rec_speed[k1, cmd_cols].tolist()))
        step(0.0)
        np.add(rec_speed[k], rec_speed[k1], trapezoid)
        np.multiply(trapezoid, half_dt, trapezoid)
        np.add(rec_q[k], trapezoid, rec_q[k1])
        read_native(k1)
        np.subtract(rec_q[k1, pred_col], rec_q[k1, fol_col], out=rec_gap[k1])
        if n_colliding():
            for c in api.simulation.getCollisions():
                if c.collider in follower_of:
                    j = follower_of[c.collider]
                    victim = labels.get(c.victim, ("", "?"))[1]
                    raise SimulationError(f"collision: follower {members[j].name!r} ran into {victim!r} at "
                                          f"t={k1 * dt:.2f} s, gap {rec_gap[k1, j]:.3f} m (run {runs[run_of[j]].key})")
        if n_teleports():
            who = [labels.get(v) for v in api.simulation.getStartingTeleportIDList()]
            raise SimulationError(f"SUMO teleported (run, vehicle) {who[:5]} at t={k1 * dt:.2f} s")
        if n_arrived():
            who = [labels.get(v) for v in api.simulation.getArrivedIDList()]
            raise SimulationError(f"(run, vehicle) {who[:5]} reached the end of the road at t={k1 * dt:.2f} s")
        if k1 in verify_at:
            _verify(api, cmd_ids, cmd_cols, rec_q[k1] - offset, rec_speed[k1], labels, k1 * dt)
    loop, loop_cpu = clock() - t_loop, _time.process_time() - cpu_loop
    if T == 1:
        _verify(api, cmd_ids, cmd_cols, rec_q[0] - offset, rec_speed[0], labels, 0.0)
    rec_pos = rec_q - offset
    out = []
    for ri, run in enumerate(runs):
        n_rows, L = lengths_t[ri], lead_col[ri]
        cols = np.arange(L + 1, L + 1 + len(run.members))
        fj = np.flatnonzero(np.asarray(run_of) == ri)
        al = np.diff(np.asarray(run.leader_speeds, dtype=float)) / dt
        out.append(Trajectory(step_length=dt, time=np.arange(n_rows) * dt,
                              leader_speed=rec_speed[:n_rows, L].copy(), leader_accel=np.append(al, al[-1]),
                              leader_pos=rec_pos[:n_rows, L].copy(),
                              follower_names=tuple(m.name for m in run.members),
                              speed=rec_speed[:n_rows, cols].copy(), accel=rec_accel[:n_rows, cols].copy(),
                              gap=rec_gap[:n_rows, fj].copy(), pos=rec_pos[:n_rows, cols].copy(),
                              timings={"loop": loop, "loop_cpu": loop_cpu} if timings else {}))
    return out


def _verify(api, ids, cols, pos, speed, labels, t) -> None:
    """SUMO's lane positions and speeds of the commanded vehicles must equal the engine's."""
    sumo_pos = np.fromiter(map(api.vehicle.getLanePosition, ids), float, len(ids))
    sumo_speed = np.fromiter(map(api.vehicle.getSpeed, ids), float, len(ids))
    dp, dv = np.abs(sumo_pos - pos[cols]), np.abs(sumo_speed - speed[cols])
    if dp.max() > POSITION_TOLERANCE or dv.max() > SPEED_TOLERANCE:
        i = int(np.argmax(dp / POSITION_TOLERANCE + dv / SPEED_TOLERANCE))
        raise SimulationError(f"SUMO diverged from the commanded motion: (run, vehicle) {labels[ids[i]]} at "
                              f"t={t:.2f} s: SUMO pos {sumo_pos[i]:.6f} m speed {sumo_speed[i]:.9f} m/s, "
                              f"engine pos {pos[cols][i]:.6f} m speed {speed[cols][i]:.9f} m/s")
