"""Recorded data → datasets: an experiment's ``[recorded]`` files imported instead of SUMO runs.

Every file of ``recorded.train`` and ``recorded.test`` is read and cleaned before
anything is written, by the adapter of its format (:data:`ADAPTERS`: :mod:`sim.recorded.openacc`,
:mod:`sim.recorded.pairs_format`), the only format-specific step: each gives a
:class:`~sim.recorded.cleaning.RecordedFile` of segments cleaned by :mod:`sim.recorded.cleaning`. Each
file then passes the consistency checks of :mod:`sim.recorded.consistency` (the units, a unit
switching within a recording); any refusal raises a ConfigError naming the file (the CLI exits 2,
nothing written). What the cleaning did beyond a small share of a file is collected in
:attr:`RecordedImport.warnings` (``python -m sim generate`` prints each as a ``warning:`` line).

Vehicles are the recorded followers (OpenACC: ``Vehicle_order`` names; pairs: the values
of the vehicle column). A car is a vehicle of the experiment
if it follows (position ≥ 2) in at least one kept training segment (and is in
``recorded.vehicles`` when given); it trains on every training file it follows in and is
tested on every test file it follows in. A car found only in test files has nothing to
learn from and is left out (listed under ``import.excluded``); so is a car only ever in
position 1 (the leader).

Dataset files (``sim.datasets.recorder.COLUMNS``): ``<car>__<stem>.csv`` when the (car, file) pair
has one kept segment, ``<car>__<stem>~s<k>.csv`` (k = 0, 1, … in time order) when it has
several. The manifest entry of each names ``scenario`` = the file stem and ``segment`` =
k, so scores of one file's segments can be pooled under the stem, ``run`` = the segment's run
for a file that names runs (pairs with a ``run`` column; absent otherwise), and ``setting`` =
the car's ACC headway setting in that run, or in that file when it names no runs
(:mod:`sim.recorded.settings`; null when the recording does not say it).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.config.experiment import ConfigError, ExperimentConfig
from sim.config.provenance import dataset_inputs
from sim.recorded.cleaning import KINDS, OPTIONAL_KINDS, Cleaning, PairReport, RecordedFile, Segment, segment_columns
from sim.recorded.consistency import check_file, file_warnings, no_segment_reasons
from sim.recorded.openacc import import_openacc
from sim.recorded.pairs_format import import_pairs
from sim.datasets.recorder import COLUMNS, columns_csv, results_dir, write_dataset

SOURCE = "recorded (no SUMO run)"
# format -> adapter(path, RecordedSpec, step_length, Cleaning) -> RecordedFile: where the rows come from
ADAPTERS = {"openacc": import_openacc, "pairs": import_pairs}
UNITS_FORMATS = ("pairs",)  # the formats whose config states units ([recorded.units])


@dataclass(frozen=True)
class ImportedFile:
    """One recorded file, parsed and cleaned; ``role`` is "train" or "test"."""

    role: str
    file: RecordedFile

    @property
    def segments(self) -> tuple[Segment, ...]:
        return self.file.segments

    @property
    def reports(self) -> tuple[PairReport, ...]:
        return self.file.reports


@dataclass(frozen=True)
class RecordedImport:
    """Everything an experiment's ``[recorded]`` files give, ready to write."""

    files: dict[str, ImportedFile]  # stem -> file, in config order (train first)
    vehicles: dict[str, dict[str, list[str]]]  # car -> {"train": [stems], "test": [stems]}
    excluded: dict[str, str]  # car -> why it is not a vehicle of the experiment
    cleaning: Cleaning
    warnings: tuple[str, ...] = ()  # what the terminal says of the files (sim.recorded.consistency.file_warnings)

    def segments(self, car: str, stem: str) -> list[Segment]:
        return [s for s in self.files[stem].segments if s.follower == car]


def segment_file_name(car: str, stem: str, index: int, count: int) -> str:
    """``<car>__<stem>.csv`` for a lone segment, ``<car>__<stem>~s<index>.csv`` otherwise."""
    return f"{car}__{stem}.csv" if count == 1 else f"{car}__{stem}~s{index}.csv"


def load_recorded(cfg: ExperimentConfig, cleaning: Cleaning | None = None) -> RecordedImport:
    """Read and clean every recorded file of ``cfg``; decide the vehicles and their files.

    ``cleaning``: default the config's (``[recorded.cleaning]`` over the :class:`Cleaning` defaults).
    """
    rec = cfg.recorded
    if rec is None:
        raise ValueError(f"{cfg.path}: no [recorded] table")
    cleaning = cleaning if cleaning is not None else Cleaning.of(rec.cleaning)
    files: dict[str, ImportedFile] = {}
    warnings: list[str] = []
    declared = {q: rec.unit(q) for q in ("speed", "gap")}
    for role, paths in (("train", rec.train), ("test", rec.test)):
        for p in paths:
            f = ADAPTERS[rec.format](p, rec, cfg.step_length, cleaning)
            check_file(f, cleaning, declared, dict(rec.columns), keys=rec.format in UNITS_FORMATS)
            warnings += file_warnings(f, cleaning)
            files[f.stem] = ImportedFile(role, f)
    followers: dict[str, dict[str, list[str]]] = {}
    for stem, imp in files.items():
        for seg in imp.segments:
            roles = followers.setdefault(seg.follower, {"train": [], "test": []})
            if stem not in roles[imp.role]:
                roles[imp.role].append(stem)
    seen = {name for imp in files.values() for name in imp.file.cars}
    excluded: dict[str, str] = {}
    for car in sorted(seen - set(followers)):
        excluded[car] = "never a follower with a kept segment (leader only, or every fragment dropped)"
    if rec.vehicles is not None:
        unknown = [v for v in rec.vehicles if v not in followers or not followers[v]["train"]]
        if unknown:
            raise ConfigError(f"{cfg.path}: recorded.vehicles: {unknown} follow(s) in no kept training segment "
                              f"(cars with training data: {', '.join(sorted(c for c, r in followers.items() if r['train']))})")
        for car in sorted(set(followers) - set(rec.vehicles)):
            excluded[car] = "not in recorded.vehicles"
    vehicles: dict[str, dict[str, list[str]]] = {}
    for car in sorted(followers):
        if car in excluded:
            continue
        if not followers[car]["train"]:
            excluded[car] = "follows only in test files (no training data)"
            continue
        vehicles[car] = followers[car]
    _refuse_untrained(files, excluded, cleaning, dict(rec.columns))
    if not vehicles:
        raise ConfigError(f"{cfg.path}: recorded.train: no car follows in a kept training segment")
    located = {car for f in files.values() for car in f.file.locations}  # named on rows: checked there (name_problem)
    for car in vehicles:
        if car in located:
            continue
        if "__" in car or not car.replace("_", "").replace("-", "").isalnum():
            raise ConfigError(f"{cfg.path}: recorded: car name {car!r} cannot name a file "
                              f"(letters, digits, '-' and single '_' only)")
    return RecordedImport(files=files, vehicles=vehicles, excluded=dict(sorted(excluded.items())), cleaning=cleaning,
                          warnings=tuple(warnings))


def _refuse_untrained(files: dict[str, ImportedFile], excluded: dict[str, str], cleaning: Cleaning,
                      columns: dict[str, str]) -> None:
    """A car its format names on its rows (``RecordedFile.locations``) and left without training data is an
    error there (a client that cannot train), not a silent exclusion; the error says what emptied each of
    its training recordings (:func:`sim.recorded.consistency.no_segment_reasons`)."""
    for car, why in excluded.items():
        if why == "not in recorded.vehicles":
            continue
        train = [f.file for f in files.values() if f.role == "train" and car in f.file.locations]
        test = [f.file for f in files.values() if f.role == "test" and car in f.file.locations]
        if train:
            reasons = [line for f in train for line in no_segment_reasons(f, car, columns)]
            raise ConfigError(f"{train[0].path}: {train[0].locations[car]}: vehicle {car!r} has no training data: "
                              f"its recordings in the training files leave no segment of at least "
                              f"{cleaning.min_length:g} s after cleaning ({' | '.join(reasons)}; see the cleaning rules "
                              f"in docs/own-data.md)")
        if test:
            raise ConfigError(f"{test[0].path}: {test[0].locations[car]}: vehicle {car!r} has no training data "
                              f"(no rows in recorded.train): a test vehicle must also drive in a training file")


def _totals(reports: list[PairReport]) -> dict:
    kinds = KINDS + tuple(k for k in OPTIONAL_KINDS if any(k in r.cells_interpolated for r in reports))
    cells = {k: sum(r.cells_interpolated.get(k, 0) for r in reports) for k in kinds}
    masked = {k: sum(r.masked.get(k, 0) for r in reports) for k in ("rate", "drift")}
    impossible = {k: n for k in (*KINDS, *OPTIONAL_KINDS) if (n := sum(r.impossible.get(k, 0) for r in reports))}
    return {"pairs": len(reports), "cells_interpolated": cells, "masked": masked,
            **({"impossible": impossible} if impossible else {}),
            "segments": sum(r.segments for r in reports),
            "dropped_fragments": sum(r.dropped_fragments for r in reports),
            "dropped_seconds": round(sum(r.dropped_seconds for r in reports), 3),
            "kept_seconds": round(sum(r.kept_seconds for r in reports), 3)}


def recorded_dataset(cfg: ExperimentConfig, imp: RecordedImport) -> tuple[dict[str, str], dict]:
    """(file name → CSV text, manifest) of an import (docs/ARCHITECTURE.md schema + ``import``)."""
    dt = cfg.step_length
    texts: dict[str, str] = {}
    entries: dict[str, dict] = {}
    for car, roles in imp.vehicles.items():
        for role in ("train", "test"):
            for stem in roles[role]:
                segs = imp.segments(car, stem)
                for seg in segs:
                    name = segment_file_name(car, stem, seg.index, len(segs))
                    cols = segment_columns(seg, dt)
                    texts[name] = columns_csv([cols[c] for c in COLUMNS])
                    entries[name] = {"vehicle": car, "scenario": stem, "segment": seg.index, "segments": len(segs),
                                     "role": role, "roles": [role], "rows": seg.rows, "leader": seg.leader,
                                     "position": seg.position, "start": round(seg.start, 3),
                                     **({"run": seg.run} if seg.run is not None else {}),
                                     "setting": imp.files[stem].file.setting_of(seg),
                                     "initial": {"leader_speed": float(seg.leader_speed[0]),
                                                 "speed": float(seg.speed[0]), "gap": float(seg.gap[0])}}
    scenarios = {}
    import_files = {}
    for stem, f in imp.files.items():
        scenarios[stem] = {"kind": cfg.recorded.format, "path": str(f.file.path), "sha256": f.file.sha256,
                           "role": f.role, **f.file.details, "samples": f.file.samples,
                           "duration": round(f.file.duration, 3)}
        import_files[stem] = {"role": f.role, "sha256": f.file.sha256, "missing_rows": f.file.missing_rows,
                              **f.file.import_details, "totals": _totals(list(f.reports)),
                              "pairs": [r.as_dict() for r in f.reports]}
    all_reports = [r for f in imp.files.values() for r in f.reports]
    manifest = {
        "experiment": cfg.name,
        "config": str(cfg.path),
        "config_hash": cfg.config_hash,
        "sim_hash": cfg.sim_hash,
        "inputs": dataset_inputs(cfg),
        "seed": cfg.seed,
        "step_length": dt,
        "sumo_version": SOURCE,
        "columns": list(COLUMNS),
        "classes": {},
        "vehicles": {car: {"class": "recorded", "train": list(r["train"]), "test": list(r["test"])}
                     for car, r in imp.vehicles.items()},
        "scenarios": scenarios,
        "files": dict(sorted(entries.items())),
        "import": {"format": cfg.recorded.format, "cleaning": imp.cleaning.as_dict(),
                   "positions": "integrated recorded speeds (trapezoid); leader_pos[0] = gap[0], pos[0] = 0",
                   "totals": _totals(all_reports), "excluded": imp.excluded, "files": import_files},
    }
    return texts, manifest


def write_recorded(cfg: ExperimentConfig, out_root: Path | None = None, imp: RecordedImport | None = None) -> Path:
    """Import (unless ``imp`` is given) and write ``<results>/<experiment>/data/`` atomically."""
    imp = imp if imp is not None else load_recorded(cfg)
    texts, manifest = recorded_dataset(cfg, imp)
    folder = (out_root or results_dir()) / cfg.name / "data"
    write_dataset(folder, texts, manifest)
    return folder


def trajectories(imp: RecordedImport, car: str, role: str, dt: float) -> dict[str, list[dict[str, np.ndarray]]]:
    """A car's segments of one role as dataset columns: stem → [columns of segment 0, 1, …]."""
    return {stem: [segment_columns(s, dt) for s in imp.segments(car, stem)] for stem in imp.vehicles[car][role]}
