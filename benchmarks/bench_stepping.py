"""Stepping benchmark: Python-controlled LinearACC platoons vs SUMO's own C++ ACC, same run.

For N = 10, 100, 1000 followers behind one leader driving an oscillation (15 ↔ 5 m/s at
±1 m/s²), time the step loop of

- ``native``: SUMO's ``carFollowModel="ACC"`` drives the followers; Python only sets the
  leader's speed and calls ``simulationStep()``;
- ``engine``: ``sim.sumo.engine.simulate`` with one batched :class:`~sim.sumo.controllers.LinearACC`
  (the exp1 class) for all followers, SUMO executing the commanded speeds.

Both use the same SUMO options (0.1 s, ballistic, collisions on) and the same initial
platoon. Runs alternate native/engine ``REPEATS`` times (the machine is shared and noisy);
medians are reported, with the ratio engine/native in vehicle-steps per second (target
>= 0.5). One extra engine run per N with ``timings=True`` says where the time goes.
Writes ``<out>/stepping.json`` atomically.

Where the time goes (measured here, µs per vehicle-step, lightly loaded machine): SUMO's
own step for the externally driven platoon costs ~1.15x the native ACC step (every vehicle
carries a TraCI speed influence); one ``setSpeed`` per vehicle adds ~0.2; the Python side
(LinearACC.bind: three row copies, one ``np.dot``, one argmin test, two row writes; the
engine's four trapezoid/gap ufuncs; collision/teleport/arrival polls) is ~4.5 µs a step
whatever N, down from ~10 µs with FollowerState + ``command``. So ``ratio_floor_python_free``
= native/(setSpeed + SUMO step) is ~0.6 at N=100-1000 and ~0.65 at N=10; at N=10 the
Python side (~0.45 per vehicle-step against a native 0.6) still holds the ratio at ~0.45.

``saturating``: followers whose command leaves its limits within a step are integrated by
RK4 sub-steps; µs per follower-step of LinearACC's float path (one follower at a time, used
up to ``SCALAR_RK4_MAX``) against its numpy form, at 1-64 such followers.
"""
from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sim.base.atomic import write_atomic
from sim.config.experiment import VehicleClass
from sim.sumo.controllers import LinearACC
from sim.sumo.engine import Follower, simulate
from sim.sumo.network import EDGE_ID, road_network, sumo_binary

STEP = 0.1
SIZES = (10, 100, 1000)
STEPS = {10: 2000, 100: 2000, 1000: 400}  # ~20k-400k vehicle-steps a run
REPEATS = 7
TARGET = 0.5
ACC_CLASS = VehicleClass(name="acc", K=(0.3, 0.6, -0.01), tau=1.5, delta=5.0, a_min=-5.0, a_max=3.0)
LENGTH = 5.0
NATIVE_VTYPE = ('<additional>\n  <vType id="acc" carFollowModel="ACC" length="5" maxSpeed="70" '
                'speedFactor="1" speedDev="0"/>\n</additional>\n')


def leader_profile(steps: int) -> np.ndarray:
    """Repeated oscillations 15 → 5 → 15 m/s at ±1 m/s² (10 s cruise, 10 s ramps, 10 s low), `steps` samples."""
    period = np.array([0.0, 10.0, 20.0, 30.0, 40.0]), np.array([15.0, 15.0, 5.0, 5.0, 15.0])
    t = np.arange(steps) * STEP
    return np.interp(t % 40.0, *period)


def platoon_positions(n: int, speed: float) -> list[float]:
    """Front-bumper positions, leader first, at the class's equilibrium gap (as the engine places them)."""
    gap = ACC_CLASS.equilibrium_gap(speed)
    last = 50.0 + LENGTH
    return [last + (n - i) * (gap + LENGTH) for i in range(n + 1)]


def run_native(n: int, vl: np.ndarray, vtype_file: Path) -> float:
    """Seconds of the native step loop (leader setSpeed + simulationStep)."""
    import libsumo

    pos = platoon_positions(n, float(vl[0]))
    net = road_network(pos[0] + float(np.sum(vl)) * STEP + 100.0)
    libsumo.start([sumo_binary("sumo"), "--net-file", str(net), "--additional-files", str(vtype_file),
                   "--step-length", repr(STEP), "--step-method.ballistic", "true",
                   "--collision.action", "warn", "--collision.mingap-factor", "0",
                   "--time-to-teleport", "-1", "--no-step-log", "true", "--no-warnings", "true"])
    try:
        libsumo.route.add("r", [EDGE_ID])
        ids = ["L"] + [str(i) for i in range(n)]
        for vid, p in zip(ids, pos):
            libsumo.vehicle.add(vid, "r", typeID="acc", depart="now", departPos=repr(p), departSpeed=repr(float(vl[0])))
        libsumo.simulationStep()
        assert libsumo.vehicle.getIDCount() == n + 1, "native platoon not fully inserted"
        libsumo.vehicle.setSpeedMode("L", 32)
        raw = libsumo.libsumo._libsumo  # the same raw bindings the engine uses: the wrapper
        set_speed, step = raw.vehicle_setSpeed, raw.simulation_step  # step adds a listener dispatch
        speeds = vl.tolist()
        t0 = time.perf_counter()
        for k in range(1, len(speeds)):
            set_speed("L", speeds[k])
            step(0.0)
        return time.perf_counter() - t0
    finally:
        libsumo.close()


def run_engine(n: int, vl: np.ndarray, timings: bool = False) -> tuple[float, dict[str, float]]:
    ctrl = LinearACC(ACC_CLASS)
    traj = simulate(vl, [Follower(str(i), ctrl, length=LENGTH) for i in range(n)], step_length=STEP,
                    verify_every=0, timings=timings)
    if traj.collisions:
        raise RuntimeError(f"benchmark platoon collided: {traj.collisions[0]}")
    return traj.timings["loop"], traj.timings


def saturating_timing(counts=(1, 8, 32, 64), repeats: int = 5) -> dict:
    """µs per follower-step of LinearACC's integration of saturating followers (50 RK4 sub-steps a
    step, the exp1 class with and without actuator lag): the float path against the numpy form,
    interleaved, median of ``repeats``; and whether the two give the same bits."""
    import dataclasses

    import sim.sumo.controllers as controllers

    out: dict[str, dict] = {}
    for lag in (0.0, 0.3):
        ctrl = LinearACC(dataclasses.replace(ACC_CLASS, actuator_lag=lag))
        d = ctrl._discretisation(STEP)
        k = d.n_state
        for n in counts:
            rng = np.random.default_rng(n)
            z = np.zeros((k + 3, n))
            z[0], z[1], z[2] = rng.uniform(0.5, 30, n), rng.uniform(0, 20, n), rng.uniform(0, 20, n)
            if k == 4:
                z[3] = rng.uniform(-3, 2, n)
            z[k], z[k + 1] = rng.uniform(-3, 2, n), 1.0
            times: dict[str, list[float]] = {"float": [], "numpy": []}
            ends = {}
            for r in range(repeats):
                for arm in (("float", "numpy") if r % 2 == 0 else ("numpy", "float")):
                    saved = controllers.SCALAR_RK4_MAX
                    controllers.SCALAR_RK4_MAX = n if arm == "float" else 0
                    try:
                        start = time.perf_counter()
                        ends[arm] = ctrl._rk4(z, d.substeps, STEP, k == 4)
                        times[arm].append((time.perf_counter() - start) / n)
                    finally:
                        controllers.SCALAR_RK4_MAX = saved
            fl, npy = statistics.median(times["float"]), statistics.median(times["numpy"])
            out[f"lag{lag}_n{n}"] = {"float_us_per_follower_step": round(1e6 * fl, 2),
                                     "numpy_us_per_follower_step": round(1e6 * npy, 2),
                                     "ratio_float_over_numpy": round(fl / npy, 3),
                                     "same_bits": all(np.array_equal(a, b) for a, b in zip(ends["float"], ends["numpy"]))}
    return {"substeps": int(d.substeps), "float_path_up_to": controllers.SCALAR_RK4_MAX, "cases": out}


def main(out_dir: Path) -> dict:
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        vtype_file = Path(tmp) / "acc.add.xml"
        vtype_file.write_text(NATIVE_VTYPE)
        run_engine(2, leader_profile(20))  # warm-up: imports, discretisation, network cache
        total = len(SIZES) * (2 * REPEATS + 1)
        with tqdm(total=total, desc="stepping benchmark", unit="run") as bar:
            for n in SIZES:
                vl = leader_profile(STEPS[n])
                veh_steps = n * (STEPS[n] - 1)
                native, engine = [], []
                for _ in range(REPEATS):
                    native.append(run_native(n, vl, vtype_file) / veh_steps)
                    bar.update()
                    engine.append(run_engine(n, vl)[0] / veh_steps)
                    bar.update()
                _, parts = run_engine(n, vl, timings=True)
                bar.update()
                ratios = [a / b for a, b in zip(native, engine)]
                results[str(n)] = {
                    "steps": STEPS[n],
                    "native_us_per_vehicle_step": 1e6 * statistics.median(native),
                    "engine_us_per_vehicle_step": 1e6 * statistics.median(engine),
                    "native_vehicle_steps_per_s": 1.0 / statistics.median(native),
                    "engine_vehicle_steps_per_s": 1.0 / statistics.median(engine),
                    "ratio": statistics.median(native) / statistics.median(engine),
                    "ratio_per_pair": ratios,
                    "engine_breakdown_us_per_vehicle_step": {
                        k: 1e6 * v / veh_steps for k, v in parts.items() if k not in ("loop", "loop_cpu")},
                    # the ratio if the Python side (controller, bookkeeping, checks) cost nothing:
                    # native against the timed run's setSpeed calls + SUMO step alone
                    "ratio_floor_python_free": statistics.median(native) * veh_steps
                                               / (parts["set_speed"] + parts["sumo_step"]),
                    "meets_target": statistics.median(native) / statistics.median(engine) >= TARGET,
                }
    report = {"benchmark": "stepping", "step_length": STEP, "repeats": REPEATS, "target_ratio": TARGET,
              "load_average_1min_at_end": os.getloadavg()[0], "cpus": os.cpu_count(),
              "controller": "LinearACC " + json.dumps(ACC_CLASS.as_dict()), "native": "SUMO carFollowModel=ACC",
              "sumo_options": "ballistic, collision.action warn, mingap-factor 0, teleport off",
              "results": results, "saturating": saturating_timing()}
    out_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(out_dir / "stepping.json", json.dumps(report, indent=2) + "\n")
    for n, r in results.items():
        b = r["engine_breakdown_us_per_vehicle_step"]
        print(f"N={n:>5}: native {r['native_us_per_vehicle_step']:.3f} us/veh-step, engine "
              f"{r['engine_us_per_vehicle_step']:.3f} -> ratio {r['ratio']:.2f} (target {TARGET}); "
              + ", ".join(f"{k} {v:.3f}" for k, v in b.items())
              + f"; ratio if Python were free {r['ratio_floor_python_free']:.2f}")
    for case, r in report["saturating"]["cases"].items():
        print(f"saturating {case}: float {r['float_us_per_follower_step']} us/follower-step, numpy "
              f"{r['numpy_us_per_follower_step']} (ratio {r['ratio_float_over_numpy']}, same bits {r['same_bits']})")
    return report
