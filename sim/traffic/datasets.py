"""A network experiment's AV data as datasets: ``python -m sim generate`` on a ``[network]`` config.

Each AV's stretches behind one leader (:class:`sim.traffic.run.Segment`, cut where SUMO
gives it another leader: a cut-in, a merge, a lane change) become the segments of its
dataset, in the schema of every dataset (docs/ARCHITECTURE.md). What differs from a
recorded import is only where the stretches come from, so the rest of the pipeline
(``make train``, ``make replay`` behind the recorded leaders) takes them unchanged.

Train and test, per AV: its driving time [t₀, t₁] is its first to last logged step. Rows
at t ≥ t₀ + (1 − f)·(t₁ − t₀) (f = ``[network] test_fraction``, default 1/3) are its test
data, the rows before its training data; a stretch crossing that time is cut there. A row
with the bumpers touching or overlapping (gap ≤ 0: a collision, SUMO lets the vehicles
overlap under ``--collision.action warn``) is not car following: it is dropped and the
stretch is cut around it. Pieces shorter than :data:`MIN_PIECE` seconds are dropped. An AV left without a training or a test
piece is not a vehicle of the experiment; the manifest's ``excluded`` says why.

Names: an AV is named by its SUMO id, with every run of other characters than ASCII
letters and digits replaced by one ``_`` (``flow_av.3`` → ``flow_av_3``). Its scenarios
are ``drive`` (training) and ``drive_test``; a piece is ``<av>__<scenario>.csv``, or
``<av>__<scenario>~s<k>.csv`` when there are several (as a recorded file's segments).
"""
from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np

from sim.config.experiment import ConfigError, ExperimentConfig
from sim.config.provenance import dataset_inputs
from sim.datasets.pairs import sumo_version
from sim.datasets.recorder import COLUMNS, results_dir, trajectory_csv, write_dataset
from sim.recorded.importer import segment_file_name
from sim.sumo.trajectory import Trajectory
from sim.traffic.run import NetworkRun, Segment, run_network

MIN_PIECE = 5.0  # s: a shorter stretch behind one leader is dropped
SCENARIOS = {"train": "drive", "test": "drive_test"}


def vehicle_name(sumo_id: str) -> str:
    """A dataset name for a SUMO vehicle id (see the module docstring)."""
    name = re.sub(r"[^A-Za-z0-9]+", "_", sumo_id).strip("_")
    return name or "av"


def _crop(traj: Trajectory, keep: np.ndarray) -> Trajectory:
    rows = np.flatnonzero(keep)
    a, b = int(rows[0]), int(rows[-1]) + 1
    cut = {k: getattr(traj, k)[a:b] for k in ("time", "leader_speed", "leader_accel", "leader_pos", "speed", "accel",
                                               "gap", "pos")}
    return replace(traj, collisions=(), **cut)


def split_pieces(segments: list[Segment], test_fraction: float, step_length: float) -> dict[str, list[tuple[Segment, Trajectory]]]:
    """{"train": [(segment, its piece)], "test": [...]} of one AV (see the module docstring)."""
    start = min(float(s.trajectory.time[0]) for s in segments)
    end = max(float(s.trajectory.time[-1]) for s in segments)
    split = start + (1.0 - test_fraction) * (end - start)
    min_rows = int(round(MIN_PIECE / step_length))
    out: dict[str, list] = {"train": [], "test": []}
    for seg in segments:
        t = seg.trajectory.time
        apart = seg.trajectory.gap[:, 0] > 0.0
        for role, keep in (("train", t < split - 1e-9), ("test", t >= split - 1e-9)):
            for run in _runs(keep & apart):
                if run.size >= min_rows:
                    out[role].append((seg, _crop(seg.trajectory, np.isin(np.arange(t.size), run))))
    return out


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """The row indices of each run of consecutive True in ``mask``."""
    rows = np.flatnonzero(mask)
    return np.split(rows, np.flatnonzero(np.diff(rows) > 1) + 1) if rows.size else []


def network_dataset(cfg: ExperimentConfig, run: NetworkRun) -> tuple[dict[str, str], dict]:
    """(file name → CSV text, manifest) of a network run's AVs."""
    dt = cfg.step_length
    net = cfg.network
    names: dict[str, str] = {}
    for vid in sorted(run.avs):
        name = vehicle_name(vid)
        while name in names.values():
            name += "_x"
        names[vid] = name
    texts, files, vehicles, excluded = {}, {}, {}, {}
    for vid in sorted(run.avs):
        name, segs = names[vid], run.segments_of(vid)
        pieces = split_pieces(segs, net.test_fraction, dt) if segs else {"train": [], "test": []}
        if not pieces["train"] or not pieces["test"]:
            excluded[name] = (f"SUMO vehicle {vid}: no {'training' if not pieces['train'] else 'test'} stretch of "
                              f"{MIN_PIECE:g} s or more behind one leader")
            continue
        vehicles[name] = {"class": net.av_classes[run.avs[vid]], "sumo_id": vid, "vtype": run.avs[vid],
                          "train": [SCENARIOS["train"]], "test": [SCENARIOS["test"]]}
        for role, got in pieces.items():
            scenario = SCENARIOS[role]
            for k, (seg, traj) in enumerate(got):
                fname = segment_file_name(name, scenario, k, len(got))
                texts[fname] = trajectory_csv(traj, 0)
                files[fname] = {"vehicle": name, "scenario": scenario, "segment": k, "segments": len(got),
                                "role": role, "roles": [role], "rows": int(traj.time.size), "leader": seg.leader,
                                "start": round(float(traj.time[0]), 3), "setting": None,
                                "initial": {"leader_speed": float(traj.leader_speed[0]), "speed": float(traj.speed[0, 0]),
                                            "gap": float(traj.gap[0, 0])}}
    if not vehicles:
        raise ConfigError(f"{cfg.path}: network.avs: no AV drove a training and a test stretch of {MIN_PIECE:g} s or "
                          f"more behind one leader ({len(run.avs)} AV(s) in the run): nothing to write as datasets")
    manifest = {
        "experiment": cfg.name, "config": str(cfg.path), "config_hash": cfg.config_hash, "sim_hash": cfg.sim_hash,
        "inputs": dataset_inputs(cfg),
        "seed": cfg.seed, "step_length": dt, "sumo_version": sumo_version(), "columns": list(COLUMNS),
        "classes": {n: cfg.classes[n].as_dict() for n in sorted(set(net.av_classes.values()))},
        "vehicles": vehicles,
        "scenarios": {s: {"kind": "network", "role": r} for r, s in SCENARIOS.items()},
        "files": dict(sorted(files.items())),
        "network": {"duration": run.duration, "warmup": run.warmup, "test_fraction": net.test_fraction,
                    "leader_changes": len(run.leader_changes), "collisions": len(run.collisions),
                    "excluded": excluded},
    }
    return texts, manifest


def write_network(cfg: ExperimentConfig, out_root: Path | None = None) -> Path:
    """Run ``cfg``'s network (its AVs driven by their classes) and write ``<results>/<experiment>/data/`` atomically."""
    texts, manifest = network_dataset(cfg, run_network(cfg))
    folder = (out_root or results_dir()) / cfg.name / "data"
    write_dataset(folder, texts, manifest)
    return folder
