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
- the engine's step loop itself (:func:`sim.sumo.loop.drive`: the trapezoid bookkeeping
  q_{k+1} = q_k + (v_k + v_{k+1})·dt/2 on q = pos + Σ lengths ahead, gap = q_pred − q, the
  collision, teleport and arrival checks, the state checks).

Native followers (:class:`~sim.sumo.native.NativeClass`) are stepped by SUMO: their speed,
acceleration and lane position are read back every step (so a controlled follower behind
one sees SUMO's state). The periodic state check compares SUMO's positions and speeds of
the commanded vehicles with the loop's every ``verify_every`` steps, at every run's
last row and at the end (1e-6 m, 1e-9 m/s). Runs shorter than the batch hold their leader's last
speed to the end of the batch and are cropped to their own rows (the last row's
leader_accel repeats the one before, as in the engine).
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from sim.config.experiment import VehicleClass
from sim.sumo.controllers import FollowerState, LinearACC
from sim.sumo.loop import Layout, Placed, Records, commanded_vtypes, drive, insert, place
from sim.sumo.native import NativeClass
from sim.sumo.network import LANE_SPEED, sumo_binary
from sim.sumo.session import Session, sumo_api, sumo_command
from sim.sumo.trajectory import Trajectory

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
    ``seed``: SUMO's (default the first run's first member's). ``timings``: where the step
    loop's time goes too (``Trajectory.timings``). Collisions, teleports and arrivals raise
    :class:`SimulationError` naming the run.
    """
    if not runs:
        return []
    dt = float(step_length)
    if min(len(r.leader_speeds) for r in runs) < 2:
        raise ValueError("every run needs at least 2 leader speeds")
    vehicles = sum(len(r.members) + 1 for r in runs)
    layout = Layout([_place(run, dt) for run in runs], dt, run_labels=[f"run {r.key}" for r in runs],
                    ids=[f"v{g}" for g in range(vehicles)])
    members = [m for run in runs for m in run.members]
    native = np.array([isinstance(m.vehicle_class, NativeClass) for m in members], dtype=bool)
    net = layout.network()
    api = sumo_api(backend)
    with tempfile.TemporaryDirectory(prefix="drivefed-batch-") as tmp:
        inputs = ["--net-file", str(net)]
        native_types: dict[str, str] = {}
        if native.any():
            lines = []
            for m in (m for m, nat in zip(members, native) if nat):
                key = repr((m.vehicle_class, m.length))
                if key not in native_types:
                    native_types[key] = f"n{len(native_types)}"
                    lines.append("  " + m.vehicle_class.vtype_xml(native_types[key], m.length, LANE_SPEED))
            add = Path(tmp) / "native.add.xml"
            add.write_text("<additional>\n" + "\n".join(lines) + "\n</additional>\n")
            inputs += ["--additional-files", str(add)]
        cmd = sumo_command(sumo_binary("sumo"), inputs, step_length=dt,
                           seed=runs[0].members[0].seed if seed is None else seed)
        if fcd_output is not None:
            cmd += ["--fcd-output", str(fcd_output), "--fcd-output.acceleration", "true", "--precision", "6"]
        session = Session(api, backend, cmd, name=net.name)
        with session.run("the batch"):
            native_cols = layout.fol_cols[native]
            mine = np.ones(vehicles, dtype=bool)  # commanded: the leaders and the Eq. 1-2 followers
            mine[native_cols] = False
            insert(session, layout, _vtypes(api, layout, members, native, native_types, dt), mine.tolist())
            read_back = _reader(session, layout, native_cols) if native_cols.size and record else None
            return drive(session, layout, lambda rec: _linear_followers(layout, members, native, rec),
                         verify_every=verify_every, phases=timings, read_back=read_back,
                         commanded=np.flatnonzero(mine) if native_cols.size else None)


def _place(run: Run, dt: float) -> Placed:
    """The run checked and placed as the engine places a platoon, each follower at its class's initial gap."""
    vl = np.asarray(run.leader_speeds, dtype=float)
    if not np.isfinite(vl).all() or vl.min() < 0 or vl.max() > LANE_SPEED:
        raise ValueError(f"run {run.key}: leader speeds must be finite, >= 0 and <= {LANE_SPEED} m/s")
    n = len(run.members)
    lengths = np.array([LEADER_LENGTH] + [m.length for m in run.members], dtype=float)
    v0 = float(vl[0])
    gaps0 = np.asarray([m.vehicle_class.initial_gap(v0) if isinstance(m.vehicle_class, NativeClass)
                        else float(LinearACC(m.vehicle_class).equilibrium_gap(v0)) for m in run.members])
    return place(vl, [m.name for m in run.members], lengths, gaps0, np.full(n + 1, v0), np.zeros(n), dt)


def _vtypes(api, layout: Layout, members: list[Member], native: np.ndarray, native_types: dict[str, str],
            dt: float) -> list[str]:
    """Every vehicle's vType: the engine's for commanded vehicles, its class's for a native follower; the vehicle
    ahead of a native follower gets SUMO's default decelerations, which its model reads as the leader's braking
    ability (a copy ``p<i>`` of its commanded vType)."""
    types = commanded_vtypes(api, layout.lengths, dt)
    type_of = [types[x] for x in layout.lengths.tolist()]
    braking: set[str] = set()
    for j, f in enumerate(layout.fol_cols.tolist()):
        if not native[j]:
            continue
        m = members[j]
        type_of[f] = native_types[repr((m.vehicle_class, m.length))]
        p = f - 1
        if type_of[p].startswith("t"):
            seen = type_of[p].replace("t", "p", 1)
            if seen not in braking:
                api.vehicletype.copy(type_of[p], seen)
                api.vehicletype.setDecel(seen, SUMO_DEFAULT_DECEL)
                api.vehicletype.setEmergencyDecel(seen, SUMO_DEFAULT_EMERGENCY_DECEL)
                api.vehicletype.setApparentDecel(seen, SUMO_DEFAULT_DECEL)
                braking.add(seen)
            type_of[p] = seen
    return type_of


def _reader(session: Session, layout: Layout, cols: np.ndarray):
    """``read_back(records, k)``: the native followers' speed, acceleration and lane position from SUMO into row k
    (a controlled follower behind one sees SUMO's state)."""
    ids = [layout.ids[g] for g in cols.tolist()]
    offset = layout.offset[cols]
    get_speed, get_accel, get_pos = session.get_speed, session.get_accel, session.get_position

    def read(rec: Records, k: int) -> None:
        rec.speed[k, cols] = np.fromiter(map(get_speed, ids), float, cols.size)
        rec.accel[k, cols] = np.fromiter(map(get_accel, ids), float, cols.size)
        rec.q[k, cols] = np.fromiter(map(get_pos, ids), float, cols.size) + offset

    return read


def _linear_followers(layout: Layout, members: list[Member], native: np.ndarray, rec: Records):
    """The Eq. 1-2 followers in one :class:`_LinearGroup` per state size, each at the law's acceleration at the
    insertion state (LinearACC.reset); ``advance(k)`` for :func:`sim.sumo.loop.drive`."""
    fol_col, pred_col, dt = layout.fol_cols, layout.pred_cols, layout.dt
    rows = [layout.placed[r].speeds.size for r in layout.run_of.tolist()]
    lin = np.flatnonzero(~native)
    groups = []
    for k_state in (3, 4):
        idx = np.asarray([j for j in lin if (members[j].vehicle_class.actuator_lag > 0) == (k_state == 4)], dtype=int)
        if idx.size:
            groups.append((_LinearGroup(idx, members, dt, layout.steps, rows), fol_col[idx], pred_col[idx]))
    for g, _, _ in groups:  # LinearACC.reset: a0 = the law's acceleration at the insertion state
        for ctrl, ix in g.by_class:
            j = g.idx[ix]
            st = FollowerState(0.0, rec.gap[0, j], rec.speed[0, fol_col[j]], rec.accel[0, fol_col[j]],
                               rec.speed[0, pred_col[j]], rec.accel[0, pred_col[j]])
            rec.accel[0, fol_col[j]] = ctrl.current_accel(st)
    speed, accel, gap = rec.speed, rec.accel, rec.gap

    def advance(k: int) -> None:
        for g, cols, preds in groups:
            v_end, a_end = g.advance(k, gap[k], speed[k], accel[k], cols, preds, dt)
            speed[k + 1, cols] = v_end
            accel[k + 1, cols] = a_end

    return advance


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
