"""Flower benchmark: per-round overhead of the Flower runner against in-process, same run.

A benchmark experiment of 100 vehicles (one 2 s cruise each, generated with SUMO into a
temporary results folder) with trivial local work (U = 1 step, b = 8) is federated for
``ROUNDS`` rounds by

- ``inprocess``: :func:`federated.federation.inprocess.run_inprocess` (median of ``REPEATS`` runs);
- ``flower``: :func:`federated.federation.flower.runner.run_flower` on Flower's simulation engine
  (a SuperLink started for the run; Ray runs the ClientApps), for the first 10 and all
  100 vehicles, without personalization;
- ``deployment``: the same on a real SuperLink + one SuperNode per vehicle on
  127.0.0.1, for 2 vehicles (each message there starts a ``flwr-clientapp`` process).

Per-round time on Flower is the ServerApp's own clock over its rounds (after the
vehicles are connected and identified); ``startup_s`` is the rest of the run's wall time
(SuperLink, ``flwr run``, Ray, identify). ``overhead_round_s`` = Flower − in-process per
round; ``ratio`` = Flower / in-process. Writes ``<out>/flower.json`` atomically.
"""
from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

ROUNDS = 5
REPEATS = 5
FLEETS = (10, 100)
DEPLOYMENT_FLEET = 2
DEPLOYMENT_ROUNDS = 2


def bench_config(n: int) -> str:
    """An experiment with ``n`` identical ACC vehicles, one short cruise each."""
    lines = [
        'seed = 1', 'step_length = 0.1', 'test = ["cruise"]', '',
        '[profiles.cruise]', 'kind = "cruise"', 'speed = 10.0', 'duration = 2.0', '',
        '[classes.acc]', 'K = [0.3, 0.6, -0.01]', 'tau = 1.5', 'delta = 5.0', 'a_min = -4.0', 'a_max = 2.5', '',
    ]
    for i in range(n):
        lines += [f"[vehicles.v{i:03d}]", 'class = "acc"', 'train = ["cruise"]', '']
    lines += ['[model]', 'methods = ["federated"]', '',
              '[federated]', f'rounds = {ROUNDS}', 'local_steps = 1', 'batch_size = 8', 'personalization_steps = 1']
    return "\n".join(lines) + "\n"


def fleet_clients(config: Path):
    import torch

    from federated.federation.client import VehicleClient
    from federated.data import load_experiment
    from federated.config import load_setup
    from federated.federation.builders import client_settings, make_strategy, make_template, vehicle_arrays

    torch.set_num_threads(1)
    setup = load_setup(config)
    data = load_experiment(setup.data_dir, setup.experiment.name)
    template = make_template(setup, "zero")
    settings = client_settings(setup.fed)
    clients = [VehicleClient(v, template, *vehicle_arrays(setup.features, vd), settings) for v, vd in data.vehicles.items()]
    return setup, clients, template, make_strategy(template, setup.fed)


def _inprocess_round(clients, template, strategy) -> float:
    from federated.federation.inprocess import run_inprocess

    times = []
    for _ in range(REPEATS):
        started = time.perf_counter()
        run_inprocess(clients, template.get_shared(), strategy, ROUNDS, progress=False)
        times.append((time.perf_counter() - started) / ROUNDS)
    return statistics.median(times)


def flower_run(setup, clients, template, strategy, rounds: int, federation, round_timeout: float = 300,
                connect_timeout: float = 120) -> dict:
    from federated.federation.flower.runner import run_flower

    started = time.perf_counter()
    result = run_flower(clients, template.get_shared(), strategy, rounds, setup=setup, method="federated",
                        federation=federation, personalize=False, progress=False, round_timeout=round_timeout,
                        connect_timeout=connect_timeout)
    wall = time.perf_counter() - started
    round_s = result.seconds["rounds"] / rounds
    return {"round_s": round_s, "wall_s": wall, "startup_s": wall - result.seconds["rounds"],
            "connect_s": result.seconds["connect"]}


def main(out_dir: Path) -> dict:
    import flwr

    from federated.federation.flower.launch import write_atomic
    from federated.federation.flower.federations import LocalDeployment, Simulation

    old_results = os.environ.get("DRIVEFED_RESULTS")
    with tempfile.TemporaryDirectory(prefix="drivefed-bench-flower-") as tmp:
        root = Path(tmp)
        config = root / "flowerbench.toml"
        config.write_text(bench_config(max(FLEETS)))
        os.environ["DRIVEFED_RESULTS"] = str(root / "results")
        try:
            from sim.config.experiment import load_config
            from sim.datasets.generate import generate

            generate(load_config(config))
            setup, clients, template, strategy = fleet_clients(config)
            record: dict = {
                "benchmark": "flower",
                "flwr": flwr.__version__,
                "cpus": os.cpu_count(),
                "load_average_1min": os.getloadavg()[0],
                "rounds": ROUNDS,
                "local_work": "U = 1 minibatch step, b = 8, 20 points per vehicle",
                "fleets": {},
            }
            bar = tqdm(total=len(FLEETS) + 1, desc="bench_flower", unit="run")
            for n in FLEETS:
                inproc = _inprocess_round(clients[:n], template, strategy)
                sim = flower_run(setup, clients[:n], template, strategy, ROUNDS, Simulation())
                record["fleets"][str(n)] = {
                    "inprocess_round_s": inproc,
                    "flower_round_s": sim["round_s"],
                    "overhead_round_s": sim["round_s"] - inproc,
                    "ratio": sim["round_s"] / inproc,
                    "flower_startup_s": sim["startup_s"],
                    "flower_connect_s": sim["connect_s"],
                    "flower_wall_s": sim["wall_s"],
                }
                bar.update()
            few = clients[:DEPLOYMENT_FLEET]
            inproc = _inprocess_round(few, template, strategy)
            dep = flower_run(setup, few, template, strategy, DEPLOYMENT_ROUNDS, LocalDeployment())
            record["deployment"] = {
                "vehicles": DEPLOYMENT_FLEET, "rounds": DEPLOYMENT_ROUNDS,
                "inprocess_round_s": inproc, "flower_round_s": dep["round_s"],
                "overhead_round_s": dep["round_s"] - inproc, "ratio": dep["round_s"] / inproc,
                "flower_startup_s": dep["startup_s"], "flower_wall_s": dep["wall_s"],
                "note": "SuperNodes poll every 3 s when idle and start a flwr-clientapp process per message (Flower 1.42)",
            }
            bar.update()
            bar.close()
        finally:
            if old_results is None:
                os.environ.pop("DRIVEFED_RESULTS", None)
            else:
                os.environ["DRIVEFED_RESULTS"] = old_results
    path = Path(out_dir) / "flower.json"
    write_atomic(path, json.dumps(record, indent=1, sort_keys=True) + "\n")
    for n, row in record["fleets"].items():
        print(f"flower simulation, {n:>3} vehicles: {row['flower_round_s']:.3f} s/round vs in-process "
              f"{row['inprocess_round_s']:.3f} (+{row['overhead_round_s']:.3f} s, x{row['ratio']:.1f}); "
              f"start-up {row['flower_startup_s']:.1f} s")
    dep = record["deployment"]
    print(f"flower deployment, {dep['vehicles']} vehicles: {dep['flower_round_s']:.2f} s/round "
          f"(+{dep['overhead_round_s']:.2f} s); start-up {dep['flower_startup_s']:.1f} s")
    print(f"wrote {path}")
    return record


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("results/bench"))
