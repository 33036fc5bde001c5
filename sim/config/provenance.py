"""What an experiment's datasets were made from, key by key: recorded in their manifest, so that a stale
refusal can list exactly what changed.

``sim_hash`` (:class:`sim.config.experiment.ExperimentConfig`) says *whether* the simulation part of a
config changed; :func:`dataset_inputs` says *what*: the parsed values of the simulation part by dotted
config key (``recorded.cleaning.min_length``, ``network.ring.length``, ``classes.acc``) and the
sha256 of every file it reads (a recorded file, a SUMO network's files). A recorded experiment's
(``[recorded]``) and a network experiment's (``[network]``) manifests hold it as ``inputs``; a simulated
experiment's manifest holds its classes, vehicles and profiles themselves. :func:`input_changes` lists
the differences of two records.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

from sim.config.experiment import ExperimentConfig


def dataset_inputs(cfg: ExperimentConfig) -> dict[str, dict[str, Any]]:
    """``{"keys": {dotted key: value}, "files": {path: sha256}}`` of a ``[recorded]`` or ``[network]``
    experiment (JSON values: what a manifest reads back). Keys are those the config states (a
    ``[recorded.cleaning]`` key left out is not listed; its default is no key's value)."""
    keys: dict[str, Any] = {"seed": cfg.seed, "step_length": cfg.step_length}
    files: tuple[Path, ...] = ()
    if cfg.recorded is not None:
        rec = cfg.recorded
        keys |= {"recorded.format": rec.format, "recorded.train": [str(p) for p in rec.train],
                 "recorded.test": [str(p) for p in rec.test],
                 "recorded.vehicles": None if rec.vehicles is None else list(rec.vehicles)}
        if rec.format == "pairs":
            keys |= {f"recorded.columns.{k}": v for k, v in rec.columns}
            keys |= {f"recorded.units.{k}": v for k, v in rec.units}
            keys["recorded.resample"] = rec.resample
        keys |= {f"recorded.cleaning.{k}": v for k, v in rec.cleaning}
        files = (*rec.train, *rec.test)
    elif cfg.network is not None:
        keys |= {f"classes.{name}": vc.as_dict() for name, vc in sorted(cfg.classes.items())}
        keys |= _dotted("network", dataclasses.asdict(cfg.network))
        files = cfg.network.files()
    else:
        raise ValueError(f"{cfg.path}: dataset_inputs: cfg has no [recorded] or [network] table")
    record = {"keys": keys, "files": {str(p): hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in files}}
    return json.loads(json.dumps(record, default=str))  # as a manifest holds it: lists, str paths


def _dotted(prefix: str, table: dict) -> dict[str, Any]:
    """A nested table's values by dotted key (``network.ring.length``)."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out |= _dotted(f"{prefix}.{key}", value)
        else:
            out[f"{prefix}.{key}"] = value
    return out


def input_changes(old: dict, new: dict) -> list[str]:
    """What differs between two :func:`dataset_inputs` records: ``<key> added`` / ``removed`` / ``changed``
    (from ``old`` to ``new``), then ``<file>: content changed`` for a file both read."""
    was, now = old.get("keys", {}), new.get("keys", {})
    out = [f"{k} added" for k in now if k not in was]
    out += [f"{k} removed" for k in was if k not in now]
    out += [f"{k} changed" for k in now if k in was and was[k] != now[k]]
    was_files, now_files = old.get("files", {}), new.get("files", {})
    out += [f"{path}: content changed" for path in now_files if path in was_files and was_files[path] != now_files[path]]
    return out
