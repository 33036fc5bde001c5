"""Training at fleet scale (results/bench/fleet.json): 1000 vehicles × 10³ points.

- **In-process round vs pooled budget.** One federated round (Alg. 1, in-process runner,
  FedAvg, per-round loss evaluation included) of V = 1000 vehicles × U = 20 local steps
  (as ``training.json``) against one pooled model taking the same U·V minibatch steps of
  the same b on all V·10³ points; a round of V/4 vehicles checks that the cost is linear
  in V (``linearity`` = full / (4 × quarter), ≈ 1). The three arms alternate
  ``REPEATS`` times; medians of CPU seconds (``time.process_time``, one thread: the
  machine is shared, wall time is recorded beside). Target: federated ≤ 1.5 × pooled.
- **Peak RSS** of this process (``ru_maxrss``) after both arms, target ≤ 4 GiB.
- **Flower's simulation engine with 1000 virtual nodes** (one per vehicle; SUMO-generated
  one-cruise datasets in a temporary results folder, trivial local work U = 1, b = 8)
  completes ``FLOWER_ROUNDS`` rounds; recorded: per-round time (the ServerApp's clock),
  start-up, and the in-process round on the same fleet and work, overhead = difference.
  ``DRIVEFED_BENCH_FLEET_FLOWER=0`` skips it; ``DRIVEFED_BENCH_FLEET_FLOWER_BUDGET`` (s,
  default 1200) bounds the wait for the nodes to identify and each round's wait (a run past
  it is recorded as not completed, with Flower's message).

Data are synthesised as in :mod:`benchmarks.bench_training` (the cost, not realism).
"""
from __future__ import annotations

import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from sim.base.atomic import write_atomic
from federated.federation.client import ClientSettings, VehicleClient
from federated.federation.inprocess import run_round
from federated.federation.strategies.fedavg import FedAvg
from federated.model.gp.training import SGDSettings, sgd_steps

from benchmarks.bench_training import fleet_template, synthetic_fleet

VEHICLES = 1000
POINTS = 1000
LOCAL_STEPS = 20
BATCH = 128
REPEATS = 3
TARGET_RATIO = 1.5
TARGET_RSS_GIB = 4.0
FLOWER_NODES = 1000
FLOWER_ROUNDS = 1


def _arms(fleet, settings) -> dict[str, list[tuple[float, float]]]:
    """(CPU s, wall s) of a federated round of the fleet, of its quarter, and of the pooled
    model's U·V steps, ``REPEATS`` times interleaved."""
    template = fleet_template()
    clients = [VehicleClient(f"v{i:04d}", template, z, t, settings) for i, (z, t) in enumerate(fleet)]
    strategy = FedAvg(template.get_shared(), template.param_bounds())
    pooled = fleet_template()
    z = np.concatenate([f[0] for f in fleet])
    t = np.concatenate([f[1] for f in fleet])
    params = {"full": template.get_shared(), "quarter": template.get_shared()}
    fleets = {"full": clients, "quarter": clients[: len(clients) // 4]}
    out: dict[str, list[tuple[float, float]]] = {"full": [], "quarter": [], "pooled": []}

    def timed(fn) -> tuple[float, float]:
        cpu, wall = time.process_time(), time.perf_counter()
        fn()
        return time.process_time() - cpu, time.perf_counter() - wall

    for r in range(REPEATS):
        for arm in ("full", "quarter"):
            def one_round(arm=arm, r=r):
                params[arm], _ = run_round(fleets[arm], params[arm], strategy, r)
            out[arm].append(timed(one_round))
        out["pooled"].append(timed(lambda r=r: sgd_steps(pooled, z, t, settings.local_steps * len(fleet),
                                                         settings.sgd, seed=r)))
    return out


def _peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB


def _flower(out: dict) -> None:
    """Flower's simulation engine with FLOWER_NODES virtual nodes, FLOWER_ROUNDS round(s)."""
    from benchmarks.bench_flower import fleet_clients, flower_run, bench_config
    from federated.federation.flower.federations import Simulation
    from federated.federation.inprocess import run_inprocess

    budget = float(os.environ.get("DRIVEFED_BENCH_FLEET_FLOWER_BUDGET", "1200"))
    old = os.environ.get("DRIVEFED_RESULTS")
    with tempfile.TemporaryDirectory(prefix="drivefed-bench-fleet-") as tmp:
        root = Path(tmp)
        config = root / "fleetbench.toml"
        config.write_text(bench_config(FLOWER_NODES).replace("rounds = 5", f"rounds = {FLOWER_ROUNDS}"))
        os.environ["DRIVEFED_RESULTS"] = str(root / "results")
        try:
            from sim.config.experiment import load_config
            from sim.datasets.generate import generate

            started = time.perf_counter()
            generate(load_config(config))
            generate_s = time.perf_counter() - started
            setup, clients, template, strategy = fleet_clients(config)
            started = time.perf_counter()
            run_inprocess(clients, template.get_shared(), strategy, FLOWER_ROUNDS, progress=False)
            inproc = (time.perf_counter() - started) / FLOWER_ROUNDS
            entry = {"nodes": FLOWER_NODES, "rounds": FLOWER_ROUNDS, "budget_s": budget,
                     "local_work": "U = 1 minibatch step, b = 8, 20 points per vehicle",
                     "generate_s": generate_s, "inprocess_round_s": inproc}
            try:
                sim = flower_run(setup, clients, template, strategy, FLOWER_ROUNDS, Simulation(), round_timeout=budget,
                                  connect_timeout=budget)  # 1000 nodes identify one after another
            except Exception as exc:  # recorded, not raised: the rest of the benchmark stands
                entry.update({"completed": False, "error": f"{type(exc).__name__}: {str(exc)[:500]}"})
            else:
                entry.update({"completed": True, "flower_round_s": sim["round_s"],
                              "overhead_round_s": sim["round_s"] - inproc, "flower_startup_s": sim["startup_s"],
                              "flower_connect_s": sim["connect_s"], "flower_wall_s": sim["wall_s"]})
        finally:
            if old is None:
                os.environ.pop("DRIVEFED_RESULTS", None)
            else:
                os.environ["DRIVEFED_RESULTS"] = old
    out["flower_simulation"] = entry


def main(out_dir: Path) -> dict:
    torch.set_num_threads(1)
    fleet = synthetic_fleet(VEHICLES, POINTS)
    settings = ClientSettings(local_steps=LOCAL_STEPS, sgd=SGDSettings(lr=0.05, batch_size=BATCH), seed=0)
    arms = _arms(fleet, settings)
    cpu = {k: statistics.median(c for c, _ in v) for k, v in arms.items()}
    wall = {k: statistics.median(w for _, w in v) for k, v in arms.items()}
    rss = _peak_rss_gib()
    result = {
        "benchmark": "fleet",
        "vehicles": VEHICLES,
        "points_per_vehicle": POINTS,
        "local_steps": LOCAL_STEPS,
        "batch_size": BATCH,
        "repeats": REPEATS,
        "gradient_steps_each_arm": LOCAL_STEPS * VEHICLES,
        "federated_round_cpu_s": cpu["full"],
        "pooled_budget_cpu_s": cpu["pooled"],
        "ratio_federated_over_pooled": cpu["full"] / cpu["pooled"],
        "target_ratio": TARGET_RATIO,
        "target_met": cpu["full"] / cpu["pooled"] <= TARGET_RATIO,
        "quarter_fleet_round_cpu_s": cpu["quarter"],
        "linearity_full_over_4x_quarter": cpu["full"] / (4 * cpu["quarter"]),
        "wall_s": wall,
        "ratio_wall": wall["full"] / wall["pooled"],
        "peak_rss_gib": rss,
        "target_rss_gib": TARGET_RSS_GIB,
        "rss_met": rss <= TARGET_RSS_GIB,
        "load_average_1min": os.getloadavg()[0],
        "cpus": os.cpu_count(),
    }
    print(json.dumps(result, indent=1, sort_keys=True), flush=True)
    if os.environ.get("DRIVEFED_BENCH_FLEET_FLOWER", "1") != "0":
        _flower(result)
    else:
        result["flower_simulation"] = {"skipped": "DRIVEFED_BENCH_FLEET_FLOWER=0"}
    result = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in result.items()}
    path = Path(out_dir) / "fleet.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(result, indent=1, sort_keys=True) + "\n")
    print(json.dumps(result["flower_simulation"], indent=1, sort_keys=True))
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("results/bench"))
