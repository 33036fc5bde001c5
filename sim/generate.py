"""Dataset generation: every (vehicle, scenario) pair of an experiment through SUMO.

Each pair is one simulation: the scenario's leader profile with the vehicle alone behind
it, driven by :class:`~sim.controllers.LinearACC` of its class, inserted at the
equilibrium gap of the initial speed. Its noise seed derives from the experiment seed and
the two names, so a pair's data do not depend on which other pairs run. The CSV numbers
are the engine's, equal to SUMO's state (checked every step here, ``verify_every=1``).
"""
from __future__ import annotations

import importlib.metadata
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from sim.config import ExperimentConfig
from sim.controllers import LinearACC
from sim.engine import Follower, simulate
from sim.profiles import leader_speeds
from sim.recorder import COLUMNS, results_dir, trajectory_csv, write_dataset


@dataclass(frozen=True)
class Job:
    """One (vehicle, scenario) simulation of an experiment."""

    vehicle: str
    scenario: str
    roles: tuple[str, ...]
    seed: int

    @property
    def file_name(self) -> str:
        return f"{self.vehicle}__{self.scenario}.csv"


def pair_seed(seed: int, vehicle: str, scenario: str) -> int:
    """A 32-bit seed from the experiment seed and the pair's names (stable across runs and platforms)."""
    ss = np.random.SeedSequence([seed, zlib.crc32(vehicle.encode()), zlib.crc32(scenario.encode())])
    return int(ss.generate_state(1)[0])


def jobs(cfg: ExperimentConfig) -> list[Job]:
    return [Job(v, s, roles, pair_seed(cfg.seed, v, s)) for v, s, roles in cfg.pairs()]


def leader_profiles(cfg: ExperimentConfig) -> dict[str, np.ndarray]:
    """Every scenario's leader speeds (raises ProfileError naming file and row for a bad csv)."""
    return {name: leader_speeds(spec, cfg.step_length) for name, spec in cfg.profiles.items()}


def sumo_version() -> str:
    return f"SUMO {importlib.metadata.version('eclipse-sumo')}"


def manifest(cfg: ExperimentConfig, job_list: list[Job], rows: dict[str, int],
             profiles: dict[str, np.ndarray]) -> dict:
    files = {}
    for job in job_list:
        files[job.file_name] = {"vehicle": job.vehicle, "scenario": job.scenario,
                                "role": job.roles[0], "roles": list(job.roles),
                                "rows": rows[job.file_name], "seed": job.seed}
    scenarios = {}
    for name, spec in cfg.profiles.items():
        entry = spec.as_dict()
        if spec.kind == "csv":
            entry["path"] = str(Path(spec.get("path")))
        entry["samples"] = int(profiles[name].size)
        scenarios[name] = entry
    return {
        "experiment": cfg.name,
        "config": str(cfg.path),
        "config_hash": cfg.config_hash,
        "sim_hash": cfg.sim_hash,
        "seed": cfg.seed,
        "step_length": cfg.step_length,
        "sumo_version": sumo_version(),
        "columns": list(COLUMNS),
        "classes": {name: vc.as_dict() for name, vc in cfg.classes.items()},
        "vehicles": {name: {"class": v.class_name, "train": list(v.train), "test": list(cfg.test)}
                     for name, v in cfg.vehicles.items()},
        "scenarios": scenarios,
        "files": files,
    }


def generate(cfg: ExperimentConfig, *, backend: str = "libsumo", out_root: Path | None = None,
             on_job_done: Callable[[Job], None] | None = None) -> Path:
    """Simulate every pair of ``cfg`` and write ``<results>/<experiment>/data/`` atomically."""
    profiles = leader_profiles(cfg)
    job_list = jobs(cfg)
    texts: dict[str, str] = {}
    rows: dict[str, int] = {}
    for job in job_list:
        ctrl = LinearACC(cfg.vehicle_class(job.vehicle), seed=job.seed)
        traj = simulate(profiles[job.scenario], [Follower(job.vehicle, ctrl)], step_length=cfg.step_length,
                        seed=job.seed, backend=backend, verify_every=1)
        texts[job.file_name] = trajectory_csv(traj, 0)
        rows[job.file_name] = int(traj.time.size)
        if on_job_done is not None:
            on_job_done(job)
    folder = (out_root or results_dir()) / cfg.name / "data"
    write_dataset(folder, texts, manifest(cfg, job_list, rows, profiles))
    return folder
