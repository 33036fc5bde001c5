"""Replay benchmark: a learned GP driving a platoon vs Linear-ACC driving the same platoon, same run.

A GP (preset ``dynamic``, linear mean, conditioned on the cap of 512 points: the costliest
prediction the pipeline builds) is trained on a passive-class run. For N = 1 (a replay
run), 8 (the string-stability platoon) and 64 followers behind a repeated oscillation,
time the engine's step loop (``Trajectory.timings["loop"]``) of

- ``linear_acc``: one batched :class:`~sim.sumo.controllers.LinearACC` of the passive class;
- ``learned_gp``: one batched :class:`~federated.replay.learned_controller.LearnedController`
  of the GP (every follower's prediction in one call per step).

Runs alternate ``REPEATS`` times (the machine is shared and noisy). The verdict uses the
fastest of the repeats of each (the run least disturbed by other processes: the code is
deterministic, so interference only ever adds time, as ``timeit`` argues); the ratio of
medians is reported beside it. Ratio = learned/linear in vehicle-steps per second
(target >= 0.5). Two pairings:

- ``bare``: the controllers as they are; the engine trusts LinearACC's output and skips
  its output checks, which it runs for any other controller (the stricter comparison);
- ``as_replayed``: both wrapped in :class:`federated.replay.closed_loop.WreckStop`, exactly as
  ``make replay`` drives the truth and the learned runs.

Side by side (``side_by_side``): V = 1, 10 and 100 runs of one follower behind one 60 s leader,
each its own model (copies of the GP), as ``make replay`` drives a test window of every
(vehicle, method): :func:`federated.replay.runs.drive_all` (one SUMO session, the models
one :class:`~federated.replay.learned_controller.LearnedFleet`) against the same runs one
session each (``Drive.alone``, the replay before batching), interleaved, fastest of
``SIDE_REPEATS``; ``speedup`` = alone / together (wall time of the whole call).

A micro-benchmark times one prediction for 8 followers three ways: the adapter's folded
numpy path, the model's own ``predict`` (numpy, standardises per call) and the same
posterior mean in torch, to justify the choice of numpy. Writes ``<out>/replay.json``.
"""
from __future__ import annotations

import copy
import json
import statistics
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from tqdm import tqdm

from sim.base.atomic import write_atomic
from federated.federation.client import ClientSettings, VehicleClient
from federated.model.features import make_feature_spec, training_pairs
from federated.model.gp.gaussian_process import GPSpec
from federated.replay.learned_controller import LearnedController
from federated.model.kinds.gp_driver import GPDriverModel
from federated.replay.runs import Drive, drive_all
from federated.replay.wreck import WreckStop
from federated.model.gp.training import SGDSettings
from sim.config.experiment import VehicleClass
from sim.sumo.controllers import FollowerState, LinearACC
from sim.sumo.engine import Follower, simulate

STEP = 0.1
SIZES = (1, 8, 64)
STEPS = {1: 3000, 8: 2000, 64: 600}
REPEATS = 7
TARGET = 0.5
SIDE_BY_SIDE = (1, 10, 100)
SIDE_STEPS = 600  # one 60 s window
SIDE_REPEATS = 3
PASSIVE = VehicleClass(name="passive", K=(10.0, 0.01, -0.01), tau=2.5, delta=7.0, a_min=-5.0, a_max=3.0)


def leader_profile(steps: int) -> np.ndarray:
    """Repeated oscillations 15 → 5 → 15 m/s at ±1 m/s² (40 s period)."""
    t = np.arange(steps) * STEP
    return np.interp(t % 40.0, [0.0, 10.0, 20.0, 30.0, 40.0], [15.0, 15.0, 5.0, 5.0, 15.0])


def trained_gp() -> GPDriverModel:
    """A dynamic-preset GP trained on 80 s of the passive class (≥ 512 points to condition on)."""
    features = make_feature_spec("dynamic")
    run = simulate(leader_profile(800), [Follower("v", LinearACC(PASSIVE))], step_length=STEP)
    cols = SimpleNamespace(gap=run.gap[:, 0], speed=run.speed[:, 0], leader_speed=run.leader_speed,
                           accel=run.accel[:, 0], leader_accel=run.leader_accel)
    x, y = training_pairs(features, cols, STEP)
    template = GPDriverModel(GPSpec(features.dim, "linear", 512), features)
    client = VehicleClient("v", template, features.standardize_x(x), features.standardize_y(y),
                           ClientSettings(local_steps=25, sgd=SGDSettings(lr=0.05, batch_size=128), seed=0))
    return client.train_local(4)


def loop_seconds(controller, n: int, vl: np.ndarray) -> float:
    followers = [Follower(str(i), controller, initial_gap=PASSIVE.equilibrium_gap(float(vl[0]))) for i in range(n)]
    traj = simulate(vl, followers, step_length=STEP, on_collision="record")
    if traj.collisions:
        raise RuntimeError(f"benchmark platoon of {n} collided: {traj.collisions[0]}")
    return traj.timings["loop"]


def torch_predictor(model: GPDriverModel):
    """The same posterior mean in torch float64 (α and the kernel against Z precomputed), for comparison."""
    p = model.predictor()
    f = model.features
    centers, scales = torch.as_tensor(f.centers), torch.as_tensor(f.scales)
    alpha = torch.as_tensor(p.alpha)
    w0, w = p.affine_mean
    w = torch.as_tensor(w)

    def predict(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            z = (torch.as_tensor(x) - centers) / scales
            t = w0 + z @ w + p.cross.torch(z.numpy()) @ alpha
            return (t * f.target_scale + f.target_center).numpy()
    return predict


def prediction_micro(model: GPDriverModel, calls: int = 3000) -> dict[str, float]:
    """Fastest-of-5 µs per prediction for 8 followers: folded numpy, model.predict, torch."""
    rng = np.random.default_rng(0)
    n = 8
    state = FollowerState(0.0, gap=rng.uniform(20, 50, n), speed=rng.uniform(5, 15, n), accel=np.zeros(n),
                          leader_speed=rng.uniform(5, 15, n), leader_accel=rng.normal(0, 0.5, n))
    x = np.column_stack([state.gap, state.leader_speed - state.speed, state.speed, state.leader_accel])
    fast = LearnedController(model)
    torch_fn = torch_predictor(model)
    reference = model.predict(x)
    for fn in (lambda: fast.predict(state, STEP), lambda: torch_fn(x)):
        np.testing.assert_allclose(fn(), reference, rtol=1e-9, atol=1e-9)
    paths = {"adapter_numpy_folded": lambda: fast.predict(state, STEP),
             "model_predict_numpy": lambda: model.predict(x),
             "torch": lambda: torch_fn(x)}
    out = {}
    for name, fn in paths.items():
        samples = []
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(calls // 5):
                fn()
            samples.append((time.perf_counter() - t0) / (calls // 5) * 1e6)
        out[name] = min(samples)
    return out


def side_by_side(model: GPDriverModel, bar) -> dict:
    """Seconds for V one-follower runs together (drive_all) and one session each (see the module docstring)."""
    vl = leader_profile(SIDE_STEPS)
    gap0 = PASSIVE.equilibrium_gap(float(vl[0]))
    out = {}
    for v in SIDE_BY_SIDE:
        drives = [Drive(vl, "v", gap0, model=copy.deepcopy(model)) for _ in range(v)]
        times: dict[str, list[float]] = {"together": [], "alone": []}
        for _ in range(SIDE_REPEATS):
            t0 = time.perf_counter()
            together = drive_all(drives, STEP)
            times["together"].append(time.perf_counter() - t0)
            bar.update()
            t0 = time.perf_counter()
            alone = [d.alone(STEP, 0) for d in drives]
            times["alone"].append(time.perf_counter() - t0)
            bar.update()
        same = all(np.array_equal(a.speed, b.speed) for a, b in zip(together, alone))
        run_steps = v * (SIDE_STEPS - 1)
        out[str(v)] = {"runs": v, "steps": SIDE_STEPS,
                       "together_us_per_run_step": min(times["together"]) / run_steps * 1e6,
                       "alone_us_per_run_step": min(times["alone"]) / run_steps * 1e6,
                       "speedup": min(times["alone"]) / min(times["together"]),
                       "same_bits": same, "seconds": {k: sorted(t) for k, t in times.items()}}
    return out


def _write_json(path: Path, record: dict) -> None:
    write_atomic(path, json.dumps(record, indent=1, sort_keys=True) + "\n")


def main(out_dir: Path) -> dict:
    torch.set_num_threads(1)
    model = trained_gp()
    pairings = {
        "bare": (lambda: LinearACC(PASSIVE), lambda: LearnedController(model)),
        "as_replayed": (lambda: WreckStop(LinearACC(PASSIVE)), lambda: WreckStop(LearnedController(model))),
    }
    results: dict = {name: {} for name in pairings}
    bar = tqdm(total=len(pairings) * len(SIZES) * REPEATS * 2 + len(SIDE_BY_SIDE) * SIDE_REPEATS * 2,
               desc="replay bench", unit="run")
    for n in SIZES:
        vl = leader_profile(STEPS[n])
        times = {(p, k): [] for p in pairings for k in ("linear_acc", "learned_gp")}
        for _ in range(REPEATS):
            for pairing, (make_linear, make_learned) in pairings.items():
                times[pairing, "linear_acc"].append(loop_seconds(make_linear(), n, vl))
                bar.update()
                times[pairing, "learned_gp"].append(loop_seconds(make_learned(), n, vl))
                bar.update()
        vehicle_steps = n * (STEPS[n] - 1)
        for pairing in pairings:
            lin = vehicle_steps / min(times[pairing, "linear_acc"])
            gp = vehicle_steps / min(times[pairing, "learned_gp"])
            results[pairing][str(n)] = {
                "followers": n,
                "steps": STEPS[n],
                "linear_acc_vehicle_steps_per_s": lin,
                "learned_gp_vehicle_steps_per_s": gp,
                "ratio": gp / lin,
                "ratio_of_medians": statistics.median(times[pairing, "linear_acc"])
                / statistics.median(times[pairing, "learned_gp"]),
                "seconds": {k: sorted(times[pairing, k]) for k in ("linear_acc", "learned_gp")},
            }
    sides = side_by_side(model, bar)
    bar.close()
    record = {
        "benchmark": "replay",
        "what": "engine step-loop rate, learned GP (dynamic preset, 512 conditioning points) vs LinearACC, same platoon, same run",
        "target_ratio": TARGET,
        "repeats": REPEATS,
        "platoons": results,
        "met": {pairing: {n: r["ratio"] >= TARGET for n, r in per_n.items()} for pairing, per_n in results.items()},
        "side_by_side": sides,
        "conditioning_points": int(model.cond_t.size),
        "prediction_us_per_call_8_followers": prediction_micro(model),
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_json(out_dir / "replay.json", record)
    for pairing, per_n in results.items():
        for n, r in per_n.items():
            print(f"  {pairing:>11} N={n:>3}: LinearACC {r['linear_acc_vehicle_steps_per_s']:,.0f} veh-steps/s, "
                  f"learned GP {r['learned_gp_vehicle_steps_per_s']:,.0f} veh-steps/s, ratio {r['ratio']:.2f} "
                  f"(medians {r['ratio_of_medians']:.2f}; target >= {TARGET})")
    for v, r in sides.items():
        print(f"  side by side V={v:>3}: {r['together_us_per_run_step']:.1f} µs a run-step together, "
              f"{r['alone_us_per_run_step']:.1f} alone: {r['speedup']:.1f}x (same bits: {r['same_bits']})")
    print("  prediction µs/call (8 followers): " + ", ".join(
        f"{k} {v:.1f}" for k, v in record["prediction_us_per_call_8_followers"].items()))
    return record
