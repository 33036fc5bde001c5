"""Sweep benchmark: 1000 single-follower 60 s pairs through sim.datasets.sweep, against SUMO's native ACC.

Every pair is the exp1-like LinearACC class of ``bench_stepping`` behind a leader driving
repeated 15 ↔ 5 m/s oscillations (600 steps of 0.1 s). Batches as the sweep plans them
(``sim.datasets.sweep.BATCH_FOLLOWERS`` followers per SUMO instance, 4 batches here). Measured,
interleaved ``REPEATS`` times (the machine is shared; medians reported):

- ``native``: the same batched harness (:func:`sim.sumo.batch.run_batch`, leaders commanded)
  with SUMO's ``carFollowModel="ACC"`` followers, in one process, not read back
  (``record=False``: the cheapest native baseline) — and, for information, read back
  every step as a dataset needs (``native_recorded``);
- ``jobs1``: the sweep in one process (:func:`sim.datasets.sweep.run_task` per batch: stepping
  and the CSV text of every dataset, not written to disk);
- ``jobs2``: the same batches on 2 worker processes (``sim.base.pool.worker_pool``).

Ratios in vehicle-steps per second (follower-steps): ``stepping`` compares the step
loops alone (what SUMO and the controllers do per step; target ≥ 0.5), in wall and in
CPU seconds (``stepping_cpu``: the shared machine's waiting for a core left out); ``end_to_end``
adds SUMO start-up, insertion and the CSV text per dataset (which native, not logging,
does not do); ``jobs2_over_jobs1`` compares end-to-end wall times (target ≥ 1.7; on a machine
others load it cannot exceed the free cores, so ``jobs2_over_jobs1_cpu_bound`` adds
jobs=1's CPU seconds over the busiest jobs=2 worker's: the ratio on idle cores). Peak
RSS per worker: ``ru_maxrss`` of each worker process after its batches. Writes
``<out>/sweep.json``.
"""
from __future__ import annotations

import os

from sim.base.threads import one_thread_each

one_thread_each()  # as `python -m sim` does (effective if numpy is not loaded yet)

import json  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from tqdm import tqdm  # noqa: E402

from benchmarks.bench_stepping import ACC_CLASS, leader_profile  # noqa: E402
from sim.base.atomic import write_atomic  # noqa: E402
from sim.sumo.batch import Member, Run, run_batch  # noqa: E402
from sim.sumo.native import NativeClass  # noqa: E402
from sim.base.pool import worker_pool  # noqa: E402
from sim.datasets.sweep import BATCH_FOLLOWERS, Batch  # noqa: E402

PAIRS = 1000
STEPS = 600  # 60 s at 0.1 s
STEP = 0.1
REPEATS = 3
TARGET_STEPPING = 0.5
TARGET_JOBS = 1.7
NATIVE_ACC = NativeClass("acc", "ACC", ())


def batches(kind: str) -> list[Batch]:
    vl = leader_profile(STEPS)
    vc = ACC_CLASS if kind == "linear" else NATIVE_ACC
    runs = [Run(f"bench:{i}", vl, (Member(f"v{i}", vc, seed=i),)) for i in range(PAIRS)]
    out = []
    for b, start in enumerate(range(0, PAIRS, BATCH_FOLLOWERS)):
        chunk = tuple(runs[start:start + BATCH_FOLLOWERS])
        out.append(Batch("bench", b, STEP, "libsumo", chunk, tuple((f"v{start + i}__osc.csv",) for i in range(len(chunk)))))
    return out


def timed_task(batch: Batch) -> dict:
    """run_task with the step loop's time and the process's peak RSS (KiB)."""
    from sim.datasets.recorder import trajectory_csv

    t0 = time.perf_counter()
    trajs = run_batch(batch.runs, step_length=batch.step_length)  # timings: the loop's wall and CPU s
    stepped = time.perf_counter()
    texts = [trajectory_csv(t, 0) for t in trajs]
    return {"loop": trajs[0].timings["loop"], "loop_cpu": trajs[0].timings["loop_cpu"], "simulate": stepped - t0, "csv": time.perf_counter() - stepped,
            "bytes": sum(map(len, texts)), "pid": os.getpid(),
            "maxrss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
            "cpu": time.process_time()}  # the worker's CPU seconds so far (a forked worker starts at 0)


def run_native(bs: list[Batch], record: bool) -> tuple[float, float, float]:
    """(loop seconds, wall seconds, loop CPU seconds) of the native batches in this process."""
    loop, cpu, t0 = 0.0, 0.0, time.perf_counter()
    for b in bs:
        t = run_batch(b.runs, step_length=STEP, record=record)[0].timings
        loop, cpu = loop + t["loop"], cpu + t["loop_cpu"]
    return loop, time.perf_counter() - t0, cpu


def run_jobs(bs: list[Batch], jobs: int) -> tuple[float, float, dict[int, int], float, float]:
    """(loop seconds summed over batches, wall seconds, {worker pid: peak RSS KiB}, CPU s of the busiest
    process, loop CPU seconds summed)."""
    results = []
    t0, cpu0 = time.perf_counter(), time.process_time()
    if jobs == 1:
        results = [timed_task(b) for b in bs]
    else:
        def done(batch, status, value):
            if status != "ok":
                raise RuntimeError(value)
            results.append(value)
        worker_pool(bs, jobs, done, timed_task)
    wall = time.perf_counter() - t0
    rss: dict[int, int] = {}
    cpu: dict[int, float] = {}
    for r in results:
        rss[r["pid"]] = max(rss.get(r["pid"], 0), r["maxrss_kib"])
        cpu[r["pid"]] = max(cpu.get(r["pid"], 0.0), r["cpu"])
    busiest = time.process_time() - cpu0 if jobs == 1 else max(cpu.values())
    return sum(r["loop"] for r in results), wall, rss, busiest, sum(r["loop_cpu"] for r in results)


def _burn(_: int = 0) -> int:
    """~0.2 s of pure-Python CPU work (no I/O, no memory traffic)."""
    s = 0
    for i in range(4_000_000):
        s += i
    return s


def machine_parallelism() -> float:
    """Wall time of two burns in one process over two burns on two forked processes:
    the speedup the machine's free cores allow right now (2.0 on two idle cores)."""
    import multiprocessing as mp

    t0 = time.perf_counter()
    _burn(), _burn()
    serial = time.perf_counter() - t0
    with mp.get_context("fork").Pool(2) as pool:
        pool.map(_burn, [0])  # workers started before timing
        t0 = time.perf_counter()
        pool.map(_burn, [0, 1], chunksize=1)
        parallel = time.perf_counter() - t0
    return serial / parallel


def main(out_dir: Path) -> dict:
    linear, native = batches("linear"), batches("native")
    veh_steps = PAIRS * (STEPS - 1)
    run_jobs(linear[:1], 1)  # warm-up: network cache, python-control discretisation
    run_native(native[:1], False)
    rec = {k: [] for k in ("native_loop", "native_wall", "native_rec_loop", "native_rec_wall",
                           "j1_loop", "j1_wall", "j2_wall", "j1_cpu", "j2_busiest_worker_cpu", "machine_2proc",
                           "native_loop_cpu", "j1_loop_cpu")}
    rss1: dict[int, int] = {}
    rss2: dict[int, int] = {}
    with tqdm(total=4 * REPEATS, desc="sweep benchmark", unit="run") as bar:
        for _ in range(REPEATS):
            a, b, c = run_native(native, False)
            rec["native_loop"].append(a)
            rec["native_wall"].append(b)
            rec["native_loop_cpu"].append(c)
            bar.update()
            a, b, r, c, d = run_jobs(linear, 1)
            rec["j1_loop_cpu"].append(d)
            rec["j1_loop"].append(a)
            rec["j1_wall"].append(b)
            rec["j1_cpu"].append(c)
            rss1.update(r)
            bar.update()
            rec["machine_2proc"].append(machine_parallelism())
            _, b, r, c, _ = run_jobs(linear, 2)
            rec["j2_wall"].append(b)
            rec["j2_busiest_worker_cpu"].append(c)
            rss2.update(r)
            bar.update()
            a, b, _ = run_native(native, True)
            rec["native_rec_loop"].append(a)
            rec["native_rec_wall"].append(b)
            bar.update()
    med = {k: statistics.median(v) for k, v in rec.items()}
    rate = {k: veh_steps / v for k, v in med.items()}
    report = {
        "benchmark": "sweep", "pairs": PAIRS, "steps": STEPS, "step_length": STEP, "repeats": REPEATS,
        "batch_followers": BATCH_FOLLOWERS, "batches": len(linear), "cpus": os.cpu_count(),
        "load_average_1min_at_start_and_end": None,
        "controller": "LinearACC " + json.dumps(ACC_CLASS.as_dict()), "native": "SUMO carFollowModel=ACC",
        "vehicle_steps_per_s": {
            "native_not_recorded_loop": rate["native_loop"], "native_not_recorded_wall": rate["native_wall"],
            "native_recorded_loop": rate["native_rec_loop"], "native_recorded_wall": rate["native_rec_wall"],
            "jobs1_loop": rate["j1_loop"], "jobs1_wall": rate["j1_wall"], "jobs2_wall": rate["j2_wall"]},
        "ratio_stepping_jobs1_over_native": med["native_loop"] / med["j1_loop"],
        # the same loops in CPU seconds (libsumo runs in-process): not inflated by waiting for a core
        "ratio_stepping_cpu_jobs1_over_native": med["native_loop_cpu"] / med["j1_loop_cpu"],
        "ratio_end_to_end_jobs1_over_native": med["native_wall"] / med["j1_wall"],
        "ratio_jobs2_over_jobs1": med["j1_wall"] / med["j2_wall"],
        # what two otherwise idle cores would give: jobs=1 CPU time over the busiest jobs=2 worker's
        # (a shared machine's other load slows the wall-clock ratio, not this one)
        "ratio_jobs2_over_jobs1_cpu_bound": med["j1_cpu"] / med["j2_busiest_worker_cpu"],
        # two pure-Python burns on 2 processes vs 1, measured just before each jobs=2 run
        "machine_two_process_speedup": med["machine_2proc"],
        "ratio_jobs2_over_jobs1_per_repeat": [a / b for a, b in zip(rec["j1_wall"], rec["j2_wall"])],
        "target_stepping": TARGET_STEPPING, "target_jobs2_over_jobs1": TARGET_JOBS,
        "meets_target_stepping": med["native_loop"] / med["j1_loop"] >= TARGET_STEPPING,
        "meets_target_end_to_end": med["native_wall"] / med["j1_wall"] >= TARGET_STEPPING,
        "meets_target_jobs": med["j1_wall"] / med["j2_wall"] >= TARGET_JOBS,
        "peak_rss_mib_per_worker": {"jobs1_process": max(rss1.values()) / 1024,
                                    "jobs2_workers": sorted(v / 1024 for v in rss2.values())},
        "seconds_median": med, "seconds_all": rec,
    }
    report["load_average_1min_at_start_and_end"] = [LOAD_AT_IMPORT, os.getloadavg()[0]]
    out_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(out_dir / "sweep.json", json.dumps(report, indent=2) + "\n")
    print(f"stepping: jobs=1 {rate['j1_loop'] / 1e6:.3f} M veh-steps/s vs native ACC {rate['native_loop'] / 1e6:.3f} "
          f"-> {report['ratio_stepping_jobs1_over_native']:.2f} (CPU time {report['ratio_stepping_cpu_jobs1_over_native']:.2f}; target {TARGET_STEPPING}); end to end "
          f"{report['ratio_end_to_end_jobs1_over_native']:.2f}; jobs=2/jobs=1 {report['ratio_jobs2_over_jobs1']:.2f} "
          f"(target {TARGET_JOBS}; CPU-bound {report['ratio_jobs2_over_jobs1_cpu_bound']:.2f}; the machine's own 2-process speedup {report['machine_two_process_speedup']:.2f}); peak RSS MiB {report['peak_rss_mib_per_worker']}; load {report['load_average_1min_at_start_and_end']}")
    return report


LOAD_AT_IMPORT = os.getloadavg()[0]
