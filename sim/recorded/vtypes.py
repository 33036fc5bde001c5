"""Calibrated cars as SUMO vehicle types: each car's Eq. 1-2 law mapped onto SUMO's ACC model.

SUMO's ACC model (``carFollowModel="ACC"``, Milanés & Shladover; SUMO 1.28) accelerates in
its gap modes by

    a = g_v·(v_L − v) + g_s·e,   e = gap − minGap − τ·v − m(v)

with one gain pair (g_v, g_s) per mode: gap control, gap closing and collision avoidance.
m(v) is SUMO's dynamic gap margin (Xiao et al.): 2 m below 10.8 m/s, 75/v − 5 m up to
15 m/s, 0 above. These laws were measured here on SUMO 1.28: equilibrium gaps at 8, 13, 20
and 25 m/s; ``tests/test_vtypes.py`` keeps them.

Eq. 1 is u = k_s·(gap − τ·v − δ) + k_v·(v_L − v) + k_a·a. :func:`acc_vtype` maps it as
follows:

- every mode's pair is (k_v, k_s), so SUMO's switching between the modes does not change
  the law;
- ``tau`` = τ and ``minGap`` = δ (exact where v > 15 m/s);
- ``accel`` = a_max, ``decel`` = −a_min.

What cannot be mapped (:data:`NOT_MAPPED`, also written into the file):

- k_a: SUMO's ACC reads no acceleration;
- the actuator lag τ_a: SUMO applies the commanded acceleration at once;
- the margin m(v) below 15 m/s;
- SUMO's own speed control, which takes over when the gap exceeds 120 m.

:func:`compare_with_law` measures the difference. It runs SUMO's ACC with the exported vType
behind a recorded leader and drivefed's law behind the same leader from the same initial
state. It does so twice: with the law as calibrated and with the law lag-free (τ_a = 0,
k_a = 0, what the vType can hold).
"""
from __future__ import annotations

import io
import json
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING
from xml.sax.saxutils import escape

import numpy as np

from sim.config.calibrated import classes_from_metrics
from sim.config.specs import ConfigError, VehicleClass
from sim.sumo.native import NativeClass

if TYPE_CHECKING:
    from sim.config.experiment import ExperimentConfig

MODE_GAINS = ("gapControlGain", "gapClosingControlGain", "collisionAvoidanceGain")  # + "Speed" / "Space"
MAX_LENGTH = 50.0  # m: the longest vehicle a vType may have (an articulated bus is ~25 m)
EMERGENCY_DECEL = 9.0  # m/s², SUMO's passenger-car default; at least the class's own braking limit
NOT_MAPPED = ("k_a (SUMO's ACC reads no acceleration)",
              "the actuator lag tau_a (SUMO applies the commanded acceleration at once)",
              "below 15 m/s SUMO adds its dynamic gap margin m(v) to minGap (2 m below 10.8 m/s)",
              "beyond a 120 m gap SUMO's speed control drives (speedControlGain)")


def check_length(length: float, name: str = "length") -> float:
    """``length`` (m) if it is a vehicle's, in (0, :data:`MAX_LENGTH`]; else a ConfigError naming ``name``."""
    if isinstance(length, bool) or not isinstance(length, (int, float)) or not 0 < length <= MAX_LENGTH:
        raise ConfigError(f"{name}: must be a vehicle length in (0, {MAX_LENGTH:g}] m, got {length!r}")
    return float(length)


def acc_vtype(vc: VehicleClass) -> NativeClass:
    """The SUMO ACC class closest to ``vc`` (see the module docstring for what is dropped)."""
    params = {"tau": vc.tau, "minGap": vc.delta, "accel": vc.a_max, "decel": -vc.a_min,
              "emergencyDecel": max(EMERGENCY_DECEL, -vc.a_min)}
    for mode in MODE_GAINS:
        params[f"{mode}Speed"] = vc.k_v
        params[f"{mode}Space"] = vc.k_s
    return NativeClass(name=vc.name, car_follow_model="ACC", params=tuple(sorted(params.items())))


def vtypes_xml(classes: dict[str, VehicleClass], source: str, length: float = 5.0, max_speed: float = 70.0) -> str:
    """A SUMO additional file: one ``<vType>`` per class (id = the car's name), the mapping stated."""
    check_length(length)
    note = [f"drivefed: calibrated Eq. 1-2 laws of {source} as SUMO ACC vehicle types.",
            "Mapped: every gap mode's gains = (k_v, k_s), tau, minGap = delta, accel = a_max, decel = -a_min.",
            "Not mapped: " + "; ".join(NOT_MAPPED) + "."]
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<additional>"]
    lines += [f"    <!-- {escape(line).replace('--', '- -')} -->" for line in note]
    for name in sorted(classes):
        vc = classes[name]
        lines.append(f"    <!-- {escape(name)}: k_a = {vc.K[2]:g}, actuator lag {vc.actuator_lag:g} s (not in the vType) -->")
        lines.append("    " + acc_vtype(vc).vtype_xml(escape(name, {'"': "&quot;"}), length, max_speed))
    lines.append("</additional>")
    return "\n".join(lines) + "\n"


def lag_free(vc: VehicleClass) -> VehicleClass:
    """``vc`` without what a vType cannot hold: τ_a = 0, k_a = 0."""
    return replace(vc, K=(vc.K[0], vc.K[1], 0.0), actuator_lag=0.0)


def compare_with_law(vc: VehicleClass, leader_speeds: np.ndarray, step_length: float, length: float = 5.0) -> dict:
    """Speed and gap RMSE (m/s, m) of SUMO's ACC with :func:`acc_vtype` against drivefed's law behind the same leader.

    SUMO's ACC is inserted by :func:`sim.sumo.batch.run_batch` (minGap + τ·v₀ + 2 m behind,
    at the leader's speed); the law starts from that state. ``as_calibrated``: ``vc`` itself;
    ``lag_free``: :func:`lag_free` of it. ``min_speed``: the leader's lowest speed (m/s;
    below 15 m/s SUMO's margin m(v) enters).
    """
    from sim.sumo.batch import Member, Run, run_batch
    from sim.sumo.controllers import LinearACC
    from sim.sumo.engine import Follower, simulate

    check_length(length)
    lead = np.asarray(leader_speeds, dtype=np.float64)
    acc = run_batch([Run(vc.name, lead, (Member(vc.name, acc_vtype(vc), length=length),))], step_length=step_length)[0]
    out = {"rows": int(lead.size), "min_speed": round(float(lead.min()), 3)}
    for label, law_class in (("lag_free", lag_free(vc)), ("as_calibrated", vc)):
        law = simulate(lead, [Follower(vc.name, LinearACC(law_class), length=length, initial_gap=float(acc.gap[0, 0]),
                                       initial_speed=float(acc.speed[0, 0]))], step_length=step_length,
                       on_collision="record")
        out[label] = {"speed_rmse": round(float(np.sqrt(np.mean((acc.speed[:, 0] - law.speed[:, 0]) ** 2))), 6),
                      "gap_rmse": round(float(np.sqrt(np.mean((acc.gap[:, 0] - law.gap[:, 0]) ** 2))), 6)}
    return out


def leader_file(manifest: dict, manifest_path: Path, vehicle: str, scenario: str) -> str:
    """The name of ``vehicle``'s first dataset file of ``scenario`` (segment 0, ``<car>__<scenario>~s0.csv`` when
    the data split into segments), as the manifest lists it."""
    files = manifest.get("files")
    found = sorted((entry.get("segment") or 0, name) for name, entry in (files.items() if isinstance(files, dict) else ())
                   if isinstance(entry, dict) and entry.get("vehicle") == vehicle and entry.get("scenario") == scenario)
    if not found:
        raise ConfigError(f"{manifest_path}: files: no dataset file of vehicle {vehicle!r}, scenario {scenario!r}; "
                          f"rerun make scenarios")
    return found[0][1]


def recorded_leader(path: Path) -> tuple[np.ndarray, float]:
    """(leader speeds m/s, step length s) of a dataset file's first stretch of contiguous rows."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")  # read once: the header, then the rows
        header = text.split("\n", 1)[0].split(",")
        table = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the dataset ({exc}); rerun make scenarios") from None
    if "time" not in header or "leader_speed" not in header or len(table) < 2:
        raise ConfigError(f"{path}: not a dataset file (columns time, leader_speed, ... and 2 rows or more)")
    time, lead = table[:, header.index("time")], table[:, header.index("leader_speed")]
    dt = float(np.median(np.diff(time)))
    breaks = np.flatnonzero(np.abs(np.diff(time) - dt) > 1e-6)
    end = int(breaks[0]) + 1 if breaks.size else len(time)
    return lead[:end], dt


def check_fresh_results(folder: Path, manifest: dict, config: "ExperimentConfig") -> None:
    """Refuse datasets or calibrated laws of another version of ``config``'s simulation part (its ``sim_hash``):
    the manifest's ``sim_hash`` (as ``make train`` checks it) and metrics.json's ``data.sim_hash`` (the datasets it
    was trained on, as ``make replay`` checks its models)."""
    where = f"{config.path}'s simulation part"
    if manifest.get("sim_hash") != config.sim_hash:
        raise ConfigError(f"{folder / 'data' / 'manifest.json'}: stale datasets, made from another version of {where}; "
                          f"rerun `make scenarios CONFIG={config.path}` and `make train CONFIG={config.path}`")
    try:
        trained = json.loads((folder / "metrics.json").read_text(encoding="utf-8")).get("data", {}).get("sim_hash")
    except (OSError, ValueError, AttributeError):
        trained = None
    if trained != config.sim_hash:
        raise ConfigError(f"{folder / 'metrics.json'}: stale calibrated laws, trained on datasets of another version "
                          f"of {where}; rerun `make train CONFIG={config.path}`")


def export_vtypes(experiment: str, results: Path, length: float = 5.0,
                  config: "ExperimentConfig | None" = None) -> tuple[str, dict]:
    """(the additional file's text, the record of vtypes.json) for a trained ``[recorded]`` experiment.

    Every car's calibrated class (``results/<exp>/metrics.json``) becomes a vType; each is
    compared with its law (:func:`compare_with_law`) behind the recorded leader of the car's
    first test file (``results/<exp>/data/``, its first segment). ``length``: m, in (0,
    :data:`MAX_LENGTH`]. ``config``: the experiment's config; given, datasets or laws of
    another version of it are refused (:func:`check_fresh_results`).
    """
    check_length(length)
    folder = Path(results) / experiment
    classes = classes_from_metrics(folder / "metrics.json")
    manifest_path = folder / "data" / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{manifest_path}: cannot read ({exc}); rerun make scenarios") from None
    if not isinstance(manifest, dict):
        raise ConfigError(f"{manifest_path}: not a manifest (a JSON object); rerun make scenarios")
    if config is not None:
        check_fresh_results(folder, manifest, config)
    cars = {}
    for car in sorted(classes):
        entry = manifest.get("vehicles", {}).get(car, {})
        tests = list(entry.get("test") or entry.get("train") or [])
        if not tests:
            raise ConfigError(f"{manifest_path}: vehicles.{car}: no dataset file to drive behind")
        lead, dt = recorded_leader(folder / "data" / leader_file(manifest, manifest_path, car, tests[0]))
        cars[car] = {"vtype": dict(acc_vtype(classes[car]).params), "k_a": classes[car].K[2],
                     "actuator_lag": classes[car].actuator_lag, "leader_file": tests[0],
                     **compare_with_law(classes[car], lead, dt, length)}
    record = {"experiment": experiment, "car_follow_model": "ACC", "length": length,
              "not_mapped": list(NOT_MAPPED), "cars": cars}
    return vtypes_xml(classes, f"experiment {experiment}", length), record
