"""Federated vs pooled training wall time (results/bench/training.json).

100 vehicles × 10⁴ points each (dynamic preset features, a linear ACC law plus noise,
synthesised in numpy: the benchmark measures training cost, not data realism). Both arms
take the **same total number of minibatch gradient steps** of the same batch size b:
federated = S rounds × U local steps × V vehicles (Alg. 1, in-process runner, FedAvg,
per-round loss evaluation included); pooled = one model, U·V steps on all 10⁶ points per
round. The two arms alternate round by round (federated round, then the pooled model's
round), so both see the same machine load on a shared machine. Target: federated ≤ 1.5 ×
pooled. A federated run with a quarter of the vehicles checks that cost grows linearly in V.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sim.atomic import write_atomic
from federated.federation.client import ClientSettings, VehicleClient
from federated.model.features import make_feature_spec
from federated.model.gp import GPSpec
from federated.model.driver_model import GPDriverModel
from federated.federation.inprocess import run_round
from federated.federation.strategy import FedAvg
from federated.model.training import SGDSettings, sgd_steps

VEHICLES = 100
POINTS = 10_000
ROUNDS = 5
LOCAL_STEPS = 20
BATCH = 128
TARGET_RATIO = 1.5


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


def _template() -> GPDriverModel:
    fs = make_feature_spec("dynamic")
    return GPDriverModel(GPSpec(fs.dim, "linear"), fs)


def interleaved_seconds(fleet, settings, rounds: int) -> tuple[float, float]:
    """Wall seconds of (federated, pooled), same total steps, alternating round by round."""
    template = _template()
    clients = [VehicleClient(f"v{i:03d}", template, z, t, settings) for i, (z, t) in enumerate(fleet)]
    strategy = FedAvg(template.get_shared(), template.param_bounds())
    pooled = _template()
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


def main(out_dir: Path) -> dict:
    torch.set_num_threads(1)
    fleet = synthetic_fleet(VEHICLES, POINTS)
    settings = ClientSettings(local_steps=LOCAL_STEPS, sgd=SGDSettings(lr=0.05, batch_size=BATCH), seed=0)
    total_steps = ROUNDS * LOCAL_STEPS * VEHICLES
    federated, pooled = interleaved_seconds(fleet, settings, ROUNDS)
    quarter, _ = interleaved_seconds(fleet[: VEHICLES // 4], settings, ROUNDS)
    result = {
        "vehicles": VEHICLES,
        "points_per_vehicle": POINTS,
        "rounds": ROUNDS,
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
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(out_dir / "training.json", json.dumps(result, indent=1, sort_keys=True) + "\n")
    print(json.dumps(result, indent=1, sort_keys=True))
    return result
