"""The personalized-FL baselines' round cost against FedAvg's, in the same run (results/bench/baselines.json).

A synthetic fleet (:func:`benchmarks.bench_training.synthetic_fleet`: V vehicles, n points each, the
dynamic preset's features, GP with the linear mean) federates in-process; every algorithm's rounds
alternate with FedAvg's (one FedAvg round, one of the algorithm's, ``ROUNDS`` times, each from the same
θ̂), so both see the same machine load, and the ratio of their median round times is reported.
Targets: ≤ 1.5 × FedAvg for the strategies whose vehicles run FedAvg's steps (FedProx, FedAvgM,
FedAdam, FedYogi, IFCA: its k loss evaluations), ≤ 3 × for those that train a personal model beside
the global one (Ditto, pFedMe, APFL). Per-FedAvg needs second derivatives, which the fleet-batched
closed-form steps do not give: its vehicles run one at a time through autograd, reported without a
target (docs/benchmarks.md).
"""
from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from sim.base.atomic import write_atomic
from benchmarks.bench_training import fleet_template, synthetic_fleet
from federated import registry
from federated.federation.builders import strategy_of
from federated.federation.client import ClientSettings, VehicleClient
from federated.federation.inprocess import run_round
from federated.model.gp.training import SGDSettings

VEHICLES, POINTS, ROUNDS = 20, 2000, 5
SETTINGS = ClientSettings(local_steps=25, sgd=SGDSettings(lr=0.05, batch_size=128), seed=0)
SERVER_SIDE = ("fedprox", "fedavgm", "fedadam", "fedyogi", "ifca")
PERSONAL = ("ditto", "pfedme", "apfl")
TARGETS = {**{m: 1.5 for m in SERVER_SIDE}, **{m: 3.0 for m in PERSONAL}, "perfedavg": None}


def _round_seconds(clients, strategy, params, round_index, states) -> float:
    start = time.perf_counter()
    run_round(clients, params, strategy, round_index, states=states)
    return time.perf_counter() - start


def main(out_dir: Path, vehicles: int = VEHICLES, points: int = POINTS, rounds: int = ROUNDS) -> dict:
    template = fleet_template()
    clients = [VehicleClient(f"v{i}", template, z, t, SETTINGS) for i, (z, t) in enumerate(synthetic_fleet(vehicles, points))]
    theta0 = template.get_shared()
    out: dict = {"vehicles": vehicles, "points": points, "rounds": rounds, "local_steps": SETTINGS.local_steps,
                 "algorithms": {}}
    for name, target in TARGETS.items():
        spec = registry.method(f"{name}_mean")
        fedavg = strategy_of(registry.method("federated_mean"), theta0, template.param_bounds(), 1)
        other = strategy_of(spec, theta0, template.param_bounds(), 1)
        start = other.initial(theta0)
        base_t, own_t, states = [], [], {}
        for r in range(rounds):
            base_t.append(_round_seconds(clients, fedavg, theta0, r, {}))
            own_t.append(_round_seconds(clients, other, start, r, states))
        ratio = statistics.median(own_t) / statistics.median(base_t)
        out["algorithms"][name] = {"fedavg_round_s": statistics.median(base_t), "round_s": statistics.median(own_t),
                                   "ratio": ratio, "target": target,
                                   "within_target": None if target is None else ratio <= target}
        print(f"{name}: {ratio:.2f} x FedAvg" + ("" if target is None else f" (target <= {target:g})"), flush=True)
    write_atomic(Path(out_dir) / "baselines.json", json.dumps(out, indent=2))
    return out
