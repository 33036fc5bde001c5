"""Dataset sweeps: every (vehicle, scenario) pair of many experiments, batched, on many cores.

Plan: each experiment's pairs become runs (:class:`sim.sumo.batch.Run`: one vehicle alone
behind the leader, or a whole ``[platoons]`` entry for one scenario), and the runs are
packed into batches of at most ``BATCH_FOLLOWERS`` followers and ``BATCH_FOLLOWER_STEPS``
follower-steps (every run of a batch is stepped as long as its longest), longest runs
first, in config order; a run whose follower draws SUMO's random numbers (Krauss, sigma > 0) is a
batch of its own, seeded with its pair seed. The plan depends only on the configs, and
every run's numbers are independent of its batch (:mod:`sim.sumo.batch`), so the datasets are
byte-identical whatever ``jobs`` or runner.

Runners: ``local`` runs batches in-process (``jobs = 1``) or on ``jobs`` worker processes
(:func:`sim.base.pool.worker_pool`: fork; each its own libsumo, one simulation at a time),
each with its own pipe, so a worker that dies (killed, SUMO crash) is seen at once: its batch
fails with a message naming the pairs, a fresh worker takes the remaining batches, and every experiment whose
batches all finished is written. ``ray`` submits each batch as a Ray task (``max_retries
= 0``) to the instance at ``$RAY_ADDRESS``, or to a local one started with ``num_cpus =
jobs`` (and shut down after); the workers import this checkout's ``sim`` (PYTHONPATH).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from sim.base.pool import worker_pool
from sim.base.signals import keeping_handlers
from sim.sumo.batch import Member, Run, run_batch
from sim.config.experiment import ExperimentConfig
from sim.datasets.recorder import results_dir, trajectory_csv

BATCH_FOLLOWERS = 250  # followers a SUMO instance at most (most of the batching gain is reached by ~100-250)
BATCH_FOLLOWER_STEPS = 200_000  # and at most this many follower-steps (padded), so long runs spread over workers
RUNNERS = ("local", "ray")


class SweepError(RuntimeError):
    """Some batches failed; the message names each failed batch's pairs and why."""


@dataclass(frozen=True)
class Batch:
    """Runs of one experiment simulated in one SUMO instance; ``files[i]`` are run i's dataset names."""

    experiment: str
    index: int
    step_length: float
    backend: str
    runs: tuple[Run, ...]
    files: tuple[tuple[str, ...], ...]

    def pairs(self) -> list[str]:
        return [f"{self.experiment}:{name.removesuffix('.csv').replace('__', '/')}" for fs in self.files for name in fs]


def plan(cfg: ExperimentConfig, profiles: dict, backend: str = "libsumo",
         batch_followers: int | None = None) -> list[Batch]:
    """The batches of one experiment (see the module doc); ``batch_followers`` default BATCH_FOLLOWERS."""
    from sim.datasets.pairs import jobs

    batch_followers = batch_followers or BATCH_FOLLOWERS
    by_pair = {(j.vehicle, j.scenario): j for j in jobs(cfg)}
    runs: list[tuple[Run, tuple[str, ...]]] = []
    done: set[tuple[str, str]] = set()
    for job in by_pair.values():
        if (job.vehicle, job.scenario) in done:
            continue
        run = pair_run(cfg, job.vehicle, job.scenario, profiles[job.scenario])
        group = [by_pair[(m.name, job.scenario)] for m in run.members]
        done.update((j.vehicle, j.scenario) for j in group)
        runs.append((run, tuple(j.file_name for j in group)))
    solo = [x for x in runs if x[0].stochastic]
    shared = sorted((x for x in runs if not x[0].stochastic), key=lambda x: -len(x[0].leader_speeds))
    groups: list[list[tuple[Run, tuple[str, ...]]]] = []
    for item in shared:
        if groups:
            followers = sum(len(r.members) for r, _ in groups[-1]) + len(item[0].members)
            padded = len(groups[-1][0][0].leader_speeds)  # the batch's longest run: it sets the steps
        if not groups or followers > batch_followers or followers * padded > BATCH_FOLLOWER_STEPS:
            groups.append([])
        groups[-1].append(item)
    groups += [[x] for x in solo]
    return [Batch(cfg.name, i, cfg.step_length, backend, tuple(r for r, _ in g), tuple(f for _, f in g))
            for i, g in enumerate(groups)]


def pair_run(cfg: ExperimentConfig, vehicle: str, scenario: str, leader_speeds) -> Run:
    """The run that simulates (vehicle, scenario): the vehicle alone behind the leader
    (``leader_speeds``, m/s per step), or its whole ``[platoons]`` entry, front first; each
    follower with its pair seed (:func:`sim.datasets.pairs.pair_seed`)."""
    from sim.datasets.pairs import pair_seed

    platoon = next((order for order in cfg.platoons.values() if vehicle in order), (vehicle,))
    members = tuple(Member(v, cfg.vehicle_class(v), pair_seed(cfg.seed, v, scenario)) for v in platoon)
    return Run(f"{cfg.name}:{scenario}:{'+'.join(platoon)}", leader_speeds, members)


def run_task(batch: Batch) -> dict[str, tuple[str, int]]:
    """Simulate one batch: {dataset file name: (CSV text, rows)}. What a worker runs."""
    seed = batch.runs[0].members[0].seed
    trajs = run_batch(batch.runs, step_length=batch.step_length, backend=batch.backend, seed=seed)
    out = {}
    for traj, files in zip(trajs, batch.files):
        for i, name in enumerate(files):
            out[name] = (trajectory_csv(traj, i), int(traj.time.size))
    return out


def _describe(batch: Batch, why: str) -> str:
    pairs = batch.pairs()
    shown = ", ".join(pairs[:8]) + (f", … ({len(pairs)} pairs)" if len(pairs) > 8 else "")
    return f"batch {batch.experiment}#{batch.index} failed ({why}); its pairs: {shown}"


def _ray_pool(batches: list[Batch], jobs: int, on_done: Callable) -> None:
    import ray

    started = not ray.is_initialized()
    try:
        if started:  # Ray's SIGTERM handler would end the command with status 15 and no line
            address = os.environ.get("RAY_ADDRESS")
            keeping_handlers(lambda: ray.init(address=address or None, num_cpus=None if address else jobs,
                                              include_dashboard=False, log_to_driver=False, configure_logging=False))
        root = str(Path(__file__).resolve().parents[2])  # the checkout holding this sim package
        env = {"PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
               "DRIVEFED_CACHE": os.environ.get("DRIVEFED_CACHE", str(Path(".cache").resolve()))}
        task = ray.remote(run_task).options(max_retries=0, num_cpus=1, runtime_env={"env_vars": env})
        refs = {task.remote(b): i for i, b in enumerate(batches)}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                batch = batches[refs.pop(ref)]
                try:
                    value = ray.get(ref)
                except Exception as exc:  # RayTaskError (the task raised), WorkerCrashedError (it died)
                    on_done(batch, "error", f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1][:300]}")
                else:
                    on_done(batch, "ok", value)
    finally:
        if started:
            ray.shutdown()


def sweep(configs: Sequence[ExperimentConfig], *, jobs: int = 1, runner: str = "local", backend: str = "libsumo",
          out_root: Path | None = None, on_batch_done: Callable[[Batch], None] | None = None
          ) -> dict[str, Path | str]:
    """Generate every experiment's datasets; {experiment: data folder written, or the failure message}.

    An experiment is written (atomically, :func:`sim.datasets.recorder.write_dataset`) as soon as
    all of its batches have finished; one with a failed batch keeps its previous data.
    """
    from sim.datasets.pairs import jobs as cfg_jobs, leader_profiles, manifest
    from sim.datasets.recorder import write_dataset

    if runner not in RUNNERS:
        raise ValueError(f"runner must be one of {RUNNERS}, got {runner!r}")
    jobs = max(1, int(jobs))
    profiles = {c.name: leader_profiles(c) for c in configs}
    batches = [b for c in configs for b in plan(c, profiles[c.name], backend)]
    pending = {c.name: sum(b.experiment == c.name for b in batches) for c in configs}
    texts: dict[str, dict[str, tuple[str, int]]] = {c.name: {} for c in configs}
    failed: dict[str, list[str]] = {}
    outcome: dict[str, Path | str] = {}
    by_name = {c.name: c for c in configs}

    def finish(name: str) -> None:
        if failed.get(name):
            outcome[name] = "; ".join(failed[name])
            return
        cfg = by_name[name]
        files = texts.pop(name)
        folder = (out_root or results_dir()) / name / "data"
        job_list = cfg_jobs(cfg)
        write_dataset(folder, {j.file_name: files[j.file_name][0] for j in job_list},
                      manifest(cfg, job_list, {k: v[1] for k, v in files.items()}, profiles[name]))
        outcome[name] = folder

    def on_done(batch: Batch, status: str, value) -> None:
        if status == "ok":
            texts[batch.experiment].update(value)
        else:
            failed.setdefault(batch.experiment, []).append(_describe(batch, value))
        if on_batch_done is not None:
            on_batch_done(batch)
        pending[batch.experiment] -= 1
        if pending[batch.experiment] == 0:
            finish(batch.experiment)

    for name, count in pending.items():
        if count == 0:
            finish(name)
    if runner == "ray":
        _ray_pool(batches, jobs, on_done)
    elif jobs == 1:
        for b in batches:
            try:
                on_done(b, "ok", run_task(b))
            except Exception as exc:  # SimulationError, NetworkError, SUMO errors: name the pairs
                on_done(b, "error", f"{type(exc).__name__}: {exc}")
    else:
        worker_pool(batches, jobs, on_done, run_task)
    return outcome
