"""Cost of the predictive-uncertainty scoring in ``make train`` (results/bench/uncertainty.json).

Issue 10's target: the variance adds ≤ 25 % to ``make train``. Measured on a small recorded
experiment (``exp3_openacc_onefile``'s one training file and three test files, four cars,
three methods, no fleet law; the vendored OpenACC files, no SUMO): ``python -m federated
train`` with the scoring on (as shipped) vs off (``score_recorded``, ``score_models`` and
the uncertainty figures and the recalibration replaced by empty results in the child process;
the residual variance "epistemic", as the exp3 configs ship it), the arms
interleaved (on, off, off, on, ...). The ratio is of CPU time (user + sys of the child,
``RUSAGE_CHILDREN``), which a shared machine's load disturbs far less than wall time;
wall time is recorded beside it. Both are medians over the repeats.
"""
from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sim.atomic import write_atomic

REPEATS = 2  # per arm
TARGET_RATIO = 1.25  # train with scoring / without
ROOT = Path(__file__).resolve().parents[1]
OPENACC = ROOT / "scenarios" / "data" / "openacc"
CARS = ("AUDI_A4", "BMW_I3", "MAZDA_3", "TESLA_MODEL3")

CONFIG = f"""# bench_uncertainty: a small recorded experiment (see benchmarks/bench_uncertainty.py)
seed = 3
step_length = 0.1

[recorded]
format = "openacc"
train = ["{OPENACC / 'short_setting_dynamic_part12.csv.gz'}"]
test = ["{OPENACC / 'long_setting_dynamic_part25.csv.gz'}", "{OPENACC / 'mixed_dynamic_part7.csv.gz'}",
        "{OPENACC / 'short_setting_dynamic_part23.csv.gz'}"]
vehicles = {json.dumps(list(CARS))}

[model]
preset = "dynamic"
inputs = ["gap", "dv", "speed", "leader_accel", "accel"]
methods = ["local", "federated", "personalized"]
cond_cap = 256
prior = "calibrated"
residual_scale = "per_car"
calibration_starts = 2
residual_variance = "epistemic"   # as exp3_openacc ships

[federated]
rounds = 10
local_steps = 10
batch_size = 64
lr = 0.05
omega = 1.0
personalization_steps = 50
"""

# The "off" arm: the same CLI with the scoring and its figures replaced by empty results.
OFF = """
import sys
import federated.pipelines.recorded as R
import federated.pipelines.train as T
import federated.report.uncertainty_figures as F
R.score_recorded = T.score_models = lambda *a, **k: ({}, {})
R.add_recalibrated = lambda *a, **k: {}
F.render_all = lambda *a, **k: {}
from federated.__main__ import main
sys.exit(main(["train", sys.argv[1]]))
"""


def timed(argv: list[str], env: dict) -> tuple[float, float]:
    """(CPU s = user + sys of the child, wall s) of one child process; raises on failure."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(argv, env=env, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), wall


def main(out_dir: Path) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_uncertainty_") as tmp:
        config = Path(tmp) / "bench_uncertainty.toml"
        config.write_text(CONFIG)
        env = {**os.environ, "DRIVEFED_RESULTS": str(Path(tmp) / "results"), "DRIVEFED_CACHE": str(Path(tmp) / "cache"),
               "PYTHONPATH": str(ROOT)}
        subprocess.run([sys.executable, "-m", "sim", "generate", str(config)], env=env, cwd=ROOT, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        arms = {"on": [sys.executable, "-m", "federated", "train", str(config)],
                "off": [sys.executable, "-c", OFF, str(config)]}
        runs: dict[str, list[tuple[float, float]]] = {"on": [], "off": []}
        loads = [os.getloadavg()[0]]
        for r in range(REPEATS):
            for arm in (("on", "off") if r % 2 == 0 else ("off", "on")):
                runs[arm].append(timed(arms[arm], env))
                loads.append(os.getloadavg()[0])
                print(f"  {arm}: cpu {runs[arm][-1][0]:.1f} s, wall {runs[arm][-1][1]:.1f} s", flush=True)
    cpu = {a: statistics.median(c for c, _ in v) for a, v in runs.items()}
    wall = {a: statistics.median(w for _, w in v) for a, v in runs.items()}
    result = {
        "config": {"cars": list(CARS), "methods": ["calibrated", "local", "federated", "personalized"],
                   "train": "short_setting_dynamic_part12", "test_files": 3, "repeats_per_arm": REPEATS},
        "cpu_seconds_with_scoring": round(cpu["on"], 2),
        "cpu_seconds_without_scoring": round(cpu["off"], 2),
        "wall_seconds_with_scoring": round(wall["on"], 2),
        "wall_seconds_without_scoring": round(wall["off"], 2),
        "ratio_cpu_with_over_without": round(cpu["on"] / cpu["off"], 3),
        "ratio_wall_with_over_without": round(wall["on"] / wall["off"], 3),
        "runs": {a: [[round(c, 2), round(w, 2)] for c, w in v] for a, v in runs.items()},
        "load_average_1min": [round(x, 2) for x in loads],
        "target_ratio": TARGET_RATIO,
        "target_met": cpu["on"] / cpu["off"] <= TARGET_RATIO,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(out_dir / "uncertainty.json", json.dumps(result, indent=1, sort_keys=True) + "\n")
    print(json.dumps(result, indent=1, sort_keys=True))
    return result
