"""The (vehicle, scenario) pairs of an experiment: their seeds, leader profiles and the dataset manifest.

What :mod:`sim.datasets.generate` and :mod:`sim.datasets.sweep` both plan from; it imports neither.
"""
from __future__ import annotations

import importlib.metadata
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.config.experiment import ExperimentConfig
from sim.sumo.profiles import leader_speeds
from sim.datasets.recorder import COLUMNS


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
        **_fleet_manifest(cfg),
    }


def _fleet_manifest(cfg: ExperimentConfig) -> dict:
    """Manifest additions of sim.datasets.fleet (only when the config has platoons or a fleet): ``platoons``, ``fleet``."""
    out: dict = {}
    if cfg.platoons:
        out["platoons"] = {name: list(order) for name, order in cfg.platoons.items()}
    if cfg.fleet is not None:
        out["fleet"] = cfg.fleet.as_dict()
    return out
