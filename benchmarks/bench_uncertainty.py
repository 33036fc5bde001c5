"""Cost of the predictive-uncertainty scoring in ``make train`` (results/bench/uncertainty.json).

The target: the variance adds ≤ 25 % to ``make train``. Measured on a small recorded
experiment (``exp3_openacc_onefile``'s one training file and three test files, four cars,
three methods, no fleet law; the vendored OpenACC files, no SUMO): ``python -m federated
train`` with the scoring on (as shipped) vs off (``score_recorded``, ``score_models`` and
the uncertainty figures and the recalibration replaced by empty results in the child process;
the residual variance "epistemic", as the exp3 configs ship it), the arms
interleaved (on, off, off, on, ...). The ratio is of CPU time (user + sys of the child,
``RUSAGE_CHILDREN``), which a shared machine's load disturbs far less than wall time;
wall time is recorded beside it. Both are medians over the repeats.

``lockstep``: in the same run, a car's sampled rollouts (8 GP methods, M = 256, two 60 s
windows, S = 20) one method after another vs all stepped together
(:func:`federated.model.evaluation.sampled_rollout.lockstep_track_rollouts`), CPU s, interleaved, and
whether the bands are bit-identical. ``mean_lockstep``: the test rollouts of a fleet's 240
models (linear-mean GPs, M = 256, one 60 s track each) one after another vs stepped together
(:func:`federated.model.evaluation.scoring.predicted_speeds`), CPU s, interleaved.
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

from sim.base.atomic import write_atomic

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


def _lockstep_members(count: int = 8, cond: int = 256):
    """``count`` linear-mean GP driver models of the exp3 inputs, conditioned on ``cond`` synthetic points each."""
    import numpy as np

    from federated.model.kinds.gp_driver import GPDriverModel
    from federated.model.features import make_feature_spec
    from federated.model.gp.gaussian_process import GPSpec

    features = make_feature_spec("dynamic", ("gap", "dv", "speed", "leader_accel", "accel"))
    members = []
    for i in range(count):
        rng = np.random.default_rng(i)
        m = GPDriverModel(GPSpec(features.dim, "linear", cond_cap=cond), features)
        z = rng.uniform(-1.5, 1.5, (cond, features.dim))
        m.condition(z, 0.3 * z[:, 1] - 0.2 * z[:, 0] + 0.05 * rng.standard_normal(cond))
        members.append(m)
    return members


def lockstep_timing(repeats: int = 3) -> dict:
    """CPU s of a car's sampled rollouts (8 GP methods, M = 256, 2 windows of 60 s, S = 20) one method
    after another vs all in lockstep (``lockstep_track_rollouts``), interleaved; the same bands bit for bit."""
    import numpy as np
    import torch

    from sim.datasets.trace import Trace
    from federated.model.evaluation.sampled_rollout import lockstep_track_rollouts, sampled_track_rollouts

    torch.set_num_threads(1)
    members = _lockstep_members()
    t = np.arange(600) * 0.1
    tracks = [Trace("car", f"w{j}", 0.1, t, 15 + 3 * np.sin(t / 6 + j), np.cos(t / 6 + j) / 2,
                         np.full(600, 14.5), np.zeros(600), np.full(600, 25.0), 0) for j in range(2)]
    seeds, rhos = list(range(len(members))), [0.9] * len(members)
    times: dict[str, list[float]] = {"per_method": [], "lockstep": []}
    for r in range(repeats):
        for arm in (("per_method", "lockstep") if r % 2 == 0 else ("lockstep", "per_method")):
            start = time.process_time()
            if arm == "lockstep":
                together = lockstep_track_rollouts(members, tracks, 0.1, 20, seeds, rhos)
            else:
                alone = [sampled_track_rollouts(m, tracks, 0.1, 20, s, rho) for m, s, rho in zip(members, seeds, rhos)]
            times[arm].append(time.process_time() - start)
    same = all(np.array_equal(a.speeds, b.speeds) for x, y in zip(alone, together) for a, b in zip(x, y))
    cpu = {a: statistics.median(v) for a, v in times.items()}
    return {"cpu_seconds_per_method": round(cpu["per_method"], 3), "cpu_seconds_lockstep": round(cpu["lockstep"], 3),
            "speedup_lockstep": round(cpu["per_method"] / cpu["lockstep"], 3), "bit_identical": same,
            "members": len(members), "cond_points": 256, "windows": len(tracks), "samples": 20}


def mean_lockstep_timing(vehicles: int = 240, repeats: int = 3) -> dict:
    """CPU s of the test rollouts of a fleet's ``vehicles`` models (linear-mean GPs, M = 256, one
    60 s track each) one after another (``predicted_speed``) vs stepped together
    (``predicted_speeds``: one batched rollout, one stacked GP mean a step), interleaved."""
    import numpy as np
    import torch

    from sim.datasets.trace import Trace
    from federated.model.evaluation.scoring import predicted_speed, predicted_speeds

    torch.set_num_threads(1)
    members = _lockstep_members(count=vehicles)
    t = np.arange(600) * 0.1
    pairs = [(m, Trace("car", f"w{j}", 0.1, t, 15 + 3 * np.sin(t / 6 + j), np.cos(t / 6 + j) / 2,
                       np.full(600, 14.5), np.zeros(600), np.full(600, 25.0), 0)) for j, m in enumerate(members)]
    times: dict[str, list[float]] = {"one_at_a_time": [], "together": []}
    for r in range(repeats):
        for arm in (("one_at_a_time", "together") if r % 2 == 0 else ("together", "one_at_a_time")):
            start = time.process_time()
            if arm == "together":
                together = predicted_speeds(pairs)
            else:
                alone = [predicted_speed(m, tr) for m, tr in pairs]
            times[arm].append(time.process_time() - start)
    cpu = {a: statistics.median(v) for a, v in times.items()}
    return {"cpu_seconds_one_at_a_time": round(cpu["one_at_a_time"], 3), "cpu_seconds_together": round(cpu["together"], 3),
            "speedup_together": round(cpu["one_at_a_time"] / cpu["together"], 3),
            "bit_identical": all(np.array_equal(a, b) for a, b in zip(alone, together)),
            "vehicles": vehicles, "cond_points": 256, "steps": 600}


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
        "lockstep": lockstep_timing(),
        "mean_lockstep": mean_lockstep_timing(),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(out_dir / "uncertainty.json", json.dumps(result, indent=1, sort_keys=True) + "\n")
    print(json.dumps(result, indent=1, sort_keys=True))
    return result
