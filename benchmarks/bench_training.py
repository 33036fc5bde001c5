"""Federated vs pooled training wall time (results/bench/training.json).

100 vehicles × 10⁴ points each (dynamic preset features, a linear ACC law plus noise,
synthesised in numpy: the benchmark measures training cost, not data realism). Both arms
take the **same total number of minibatch gradient steps** of the same batch size b:
federated = S rounds × U local steps × V vehicles (Alg. 1, in-process runner, FedAvg,
per-round loss evaluation included); pooled = one model, U·V steps on all 10⁶ points per
round. The two arms alternate round by round (federated round, then the pooled model's
round), so both see the same machine load on a shared machine. Target: federated ≤ 1.5 ×
pooled. A federated run with a quarter of the vehicles checks that cost grows linearly in V.

The federated round fits its vehicles together (:mod:`federated.model.gp.batched_training`).
``vehicle_step`` reports what one vehicle's minibatch step costs on that path for fleets of
V = 1, 10, 100, 1000 (:func:`sgd_steps_batched` alone, and a whole in-process round per
vehicle-step, its loss evaluation and FedAvg included) beside the floor: one b × b Cholesky
(``torch.linalg.cholesky`` of a kernel matrix of the data), measured before and after every
timing in the same run; ``one_vehicle_at_a_time`` is the same step through
:func:`~federated.model.gp.training.sgd_steps` (autograd, one model). Target: a federated
vehicle-step ≤ 3 × the floor at V = 100.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sim.base.atomic import write_atomic
from federated.federation.client import ClientSettings, VehicleClient
from federated.model.features import make_feature_spec
from federated.model.gp.gaussian_process import DTYPE, GPSpec, noise_var
from federated.model.gp.kernels import RBF
from federated.model.kinds.gp_driver import GPDriverModel
from federated.federation.inprocess import run_round
from federated.federation.strategies.fedavg import FedAvg
from federated.model.gp.batched_training import sgd_steps_batched
from federated.model.gp.training import SGDSettings, sgd_steps

VEHICLES = 100
POINTS = 10_000
ROUNDS = 5
LOCAL_STEPS = 20
BATCH = 128
TARGET_RATIO = 1.5
FLEETS = {1: 20, 10: 20, 100: 20, 1000: 4}  # V: local steps U of the vehicle-step timing (few at V = 1000)
STEP_TARGET = 3.0  # a federated vehicle-step ≤ 3 × one b × b Cholesky at V = 100


def synthetic_fleet(vehicles: int, points: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per vehicle (z, t): states around equilibrium and a = (k_s Δd + k_v Δv)/(1 − k_a) + noise."""
    fs = make_feature_spec("dynamic")
    rng = np.random.default_rng(seed)
    fleet = []
    for _ in range(vehicles):
        k_s, k_v, tau = rng.uniform(0.1, 0.5), rng.uniform(0.3, 1.0), rng.uniform(1.0, 2.0)
        v = rng.uniform(5, 25, points)
        gap = tau * v + 5 + rng.normal(0, 3, points)
        dv = rng.normal(0, 1.5, points)
        al = rng.normal(0, 0.5, points)
        a = (k_s * (gap - tau * v - 5) + k_v * dv) / 1.01 + rng.normal(0, 0.05, points)
        x = np.column_stack([gap, dv, v, al])
        fleet.append((fs.standardize_x(x), fs.standardize_y(a)))
    return fleet


def fleet_template() -> GPDriverModel:
    fs = make_feature_spec("dynamic")
    return GPDriverModel(GPSpec(fs.dim, "linear"), fs)


def interleaved_seconds(fleet, settings, rounds: int) -> tuple[float, float]:
    """Wall seconds of (federated, pooled), same total steps, alternating round by round."""
    template = fleet_template()
    clients = [VehicleClient(f"v{i:03d}", template, z, t, settings) for i, (z, t) in enumerate(fleet)]
    strategy = FedAvg(template.get_shared(), template.param_bounds())
    pooled = fleet_template()
    z = np.concatenate([f[0] for f in fleet])
    t = np.concatenate([f[1] for f in fleet])
    params = template.get_shared()
    fed_s = pooled_s = 0.0
    for r in tqdm(range(rounds), desc=f"federated vs pooled, V={len(fleet)}"):
        start = time.perf_counter()
        params, _ = run_round(clients, params, strategy, r)
        fed_s += time.perf_counter() - start
        start = time.perf_counter()
        sgd_steps(pooled, z, t, settings.local_steps * len(fleet), settings.sgd, seed=r)
        pooled_s += time.perf_counter() - start
    return fed_s, pooled_s


def cholesky_seconds(fleet, b: int, reps: int = 400) -> float:
    """Seconds of one ``torch.linalg.cholesky`` of a b × b kernel matrix of the first vehicle's data (the floor)."""
    model = fleet_template()
    params = {k: torch.as_tensor(v, dtype=DTYPE) for k, v in model.get_shared().items()}
    z = torch.as_tensor(fleet[0][0][:b], dtype=DTYPE)
    K = RBF().matrix(params, z, z) + noise_var(params) * torch.eye(b, dtype=DTYPE)
    torch.linalg.cholesky(K)
    start = time.perf_counter()
    for _ in range(reps):
        torch.linalg.cholesky(K)
    return (time.perf_counter() - start) / reps


def vehicle_step(fleet, settings, fleets: dict[int, int]) -> dict:
    """{V: ms a vehicle-step of the batched path, the floor beside it, ratios} for fleets {V: steps}.

    A fleet larger than ``fleet`` reuses its vehicles' data (each copy its own seed)."""
    out = {}
    sgd = settings.sgd
    for V, steps in fleets.items():
        data = [fleet[i % len(fleet)] for i in range(V)]
        models = [fleet_template() for _ in range(V)]
        before = cholesky_seconds(fleet, sgd.batch_size)
        start = time.perf_counter()
        sgd_steps_batched(models, [z for z, _ in data], [t for _, t in data], steps, sgd, list(range(V)))
        batched = (time.perf_counter() - start) / (V * steps)
        template = fleet_template()
        clients = [VehicleClient(f"v{i:04d}", template, z, t, replace(settings, local_steps=steps))
                   for i, (z, t) in enumerate(data)]
        strategy = FedAvg(template.get_shared(), template.param_bounds())
        start = time.perf_counter()
        run_round(clients, template.get_shared(), strategy, 0)
        round_step = (time.perf_counter() - start) / (V * steps)
        floor = 0.5 * (before + cholesky_seconds(fleet, sgd.batch_size))
        out[str(V)] = {
            "steps": steps,
            "batched_ms": round(1e3 * batched, 4),
            "federated_round_ms": round(1e3 * round_step, 4),
            "cholesky_floor_ms": round(1e3 * floor, 4),
            "batched_over_floor": round(batched / floor, 3),
            "federated_round_over_floor": round(round_step / floor, 3),
        }
    return out


def one_at_a_time(fleet, settings, vehicles: int, steps: int) -> dict:
    """ms a vehicle-step through sgd_steps (one model, autograd) beside the floor."""
    before = cholesky_seconds(fleet, settings.sgd.batch_size)
    start = time.perf_counter()
    for i, (z, t) in enumerate(fleet[:vehicles]):
        sgd_steps(fleet_template(), z, t, steps, settings.sgd, seed=i)
    seconds = (time.perf_counter() - start) / (vehicles * steps)
    floor = 0.5 * (before + cholesky_seconds(fleet, settings.sgd.batch_size))
    return {"vehicles": vehicles, "steps": steps, "ms": round(1e3 * seconds, 4), "cholesky_floor_ms": round(1e3 * floor, 4),
            "over_floor": round(seconds / floor, 3)}


def main(out_dir: Path, vehicles: int = VEHICLES, rounds: int = ROUNDS, fleets: dict[int, int] | None = None) -> dict:
    """The full benchmark by default; smaller ``vehicles``/``rounds``/``fleets`` for a shared machine
    (the JSON records the sizes run)."""
    torch.set_num_threads(1)
    fleet = synthetic_fleet(vehicles, POINTS)
    settings = ClientSettings(local_steps=LOCAL_STEPS, sgd=SGDSettings(lr=0.05, batch_size=BATCH), seed=0)
    total_steps = rounds * LOCAL_STEPS * vehicles
    # warm-up, untimed: torch's first optimiser step imports torch._dynamo (seconds)
    sgd_steps_batched([fleet_template()], [fleet[0][0]], [fleet[0][1]], 2, settings.sgd, [0])
    sgd_steps(fleet_template(), fleet[0][0], fleet[0][1], 2, settings.sgd, seed=0)
    federated, pooled = interleaved_seconds(fleet, settings, rounds)
    quarter, _ = interleaved_seconds(fleet[: vehicles // 4], settings, rounds)
    steps = one_at_a_time(fleet, settings, vehicles=min(vehicles, 10), steps=LOCAL_STEPS)
    per_vehicle = vehicle_step(fleet, settings, FLEETS if fleets is None else fleets)
    result = {
        "vehicles": vehicles,
        "points_per_vehicle": POINTS,
        "rounds": rounds,
        "local_steps": LOCAL_STEPS,
        "batch_size": BATCH,
        "total_gradient_steps_each_arm": total_steps,
        "pooled_seconds": round(pooled, 3),
        "federated_seconds": round(federated, 3),
        "ratio_federated_over_pooled": round(federated / pooled, 3),
        "target_ratio": TARGET_RATIO,
        "target_met": federated / pooled <= TARGET_RATIO,
        "federated_seconds_quarter_fleet": round(quarter, 3),
        "linearity_full_over_4x_quarter": round(federated / (4 * quarter), 3),
        "torch_threads": torch.get_num_threads(),
        "federated_ms_per_vehicle_step": round(1e3 * federated / total_steps, 4),
        "one_vehicle_at_a_time": steps,
        "vehicle_step": per_vehicle,
        "vehicle_step_target_over_floor": STEP_TARGET,
        "vehicle_step_target_met": per_vehicle.get("100", {}).get("federated_round_over_floor", math.inf) <= STEP_TARGET,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(out_dir / "training.json", json.dumps(result, indent=1, sort_keys=True) + "\n")
    print(json.dumps(result, indent=1, sort_keys=True))
    return result
