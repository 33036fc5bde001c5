"""Network benchmark: AVs in a SUMO network driven by drivefed vs the same network driven by SUMO alone.

On ``scenarios/networks/exp5_ring.toml`` (22 vehicles on the 230 m ring), time
:func:`sim.traffic.run.run_network` for

- ``native``: penetration 0, SUMO's IDM humans drive all 22 vehicles: Python only steps;
- ``drivefed``: 11 of them AVs of class ``acc``. drivefed reads each AV's leader
  (``getLeader``), logs its row, runs one batched :class:`~sim.sumo.controllers.LinearACC`
  for all of them and sets their speeds.

Same vehicles, steps and SUMO options (trace off). The runs alternate ``REPEATS`` times
because the machine is shared and noisy, and the medians are reported. The ratio is
native/drivefed wall time for the same vehicle-steps: the share of SUMO's own speed that
AVs driven from Python keep. Writes ``<out>/network.json`` atomically.
"""
from __future__ import annotations

import json
import statistics
import time
from dataclasses import replace
from pathlib import Path

from sim.base.atomic import write_atomic
from sim.config.experiment import load_config
from sim.traffic.run import network_variant, run_network

RING = Path(__file__).resolve().parents[1] / "scenarios" / "networks" / "exp5_ring.toml"
DURATION = 300.0  # s simulated a run
AVS = 11
REPEATS = 3


def timed(cfg, net) -> tuple[float, int]:
    """(wall s, vehicle-steps) of one run."""
    t0 = time.perf_counter()
    run = run_network(cfg, network=net, trace=False)
    wall = time.perf_counter() - t0
    return wall, int(run.metrics.vehicles * round(net.duration / cfg.step_length))


def main(out_dir: Path) -> dict:
    cfg = load_config(RING)
    native = replace(network_variant(cfg, 0, None), duration=DURATION, warmup=0.0)
    avs = replace(network_variant(cfg, AVS, "acc"), duration=DURATION, warmup=0.0)
    timed(cfg, replace(avs, duration=10.0))  # warm-up: imports, the ring's netconvert cache
    walls: dict[str, list[float]] = {"native": [], "drivefed": []}
    steps = 0
    for _ in range(REPEATS):
        for label, net in (("native", native), ("drivefed", avs)):
            wall, steps = timed(cfg, net)
            walls[label].append(wall)
    med = {k: statistics.median(v) for k, v in walls.items()}
    report = {
        "network": "exp5_ring", "vehicles": 22, "avs": AVS, "duration_s": DURATION, "vehicle_steps": steps,
        "native_us_per_vehicle_step": 1e6 * med["native"] / steps,
        "drivefed_us_per_vehicle_step": 1e6 * med["drivefed"] / steps,
        "ratio": med["native"] / med["drivefed"],
        "ratio_per_pair": [a / b for a, b in zip(walls["native"], walls["drivefed"])],
        "repeats": REPEATS,
    }
    print(json.dumps(report, indent=1), flush=True)
    write_atomic(Path(out_dir) / "network.json", json.dumps(report, indent=2) + "\n")
    return report
