"""Closed-loop replay of a ``[recorded]`` experiment: every model drives behind the RECORDED leader.

For each method with saved models (``calibrated`` included), car and test file, every
segment of the file (``<car>__<stem>.csv`` or ``<car>__<stem>~s<k>.csv``, read with
:func:`federated.data.read_segments`, the test files alone) is driven in SUMO (``sim.sumo.engine.simulate``,
``on_collision="record"``, a collided car stops: :class:`~federated.replay.wreck.WreckStop`; runs side by side:
:mod:`federated.replay.runs`):

- the leader follows the recorded leader speed v_L[k] exactly (the engine's leader);
- the follower starts from the recorded state: speed v[0] (``Follower.initial_speed``)
  and bumper-to-bumper gap g[0], acceleration 0 (the engine's convention), and is then
  driven by the model alone, the state it sees being SUMO's.

Scores against the recorded follower, segments of one file pooled under the file's stem:

- whole segments: speed/gap RMSE √(Σ_k (x_sim[k] − x_rec[k])² / N) over every sample of every segment;
- 60 s windows (:func:`sim.recorded.calibration.windows`: consecutive, a remainder < 30 s joins the
  last), each a fresh SUMO run started from the recorded state at the window's start.
  The recorded spacing (a sensor) drifts against the integral of the recorded speeds by
  tens of metres over a long file, so a whole-segment gap RMSE partly measures that
  drift: the windows are the HEADLINE (``speed_rmse``/``gap_rmse`` of the entry),
  ``whole`` beside them;
- safety of the whole-segment runs (:func:`federated.replay.safety.safety_metrics`):
  min gap, min TTC, SUMO's collisions (and those of the window runs), max |jerk|.

``true`` = the recorded car's own safety metrics over the same segments (min gap, min
TTC, gap-below-zero onsets as collisions, max |jerk| from the 10 Hz speed log).

String stability per car: see :mod:`federated.replay.recorded_stability`.
"""
from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sim.base.progress import progress_bar
from sim.datasets.trace import Trace
from sim.recorded.calibration import WINDOW, windows
from sim.sumo.engine import SimulationError
from sim.datasets.generate import pair_seed
from sim.datasets.recorder import results_dir

from federated.config import load_setup
from federated.data import read_segments
from federated.records import rounded
from federated.replay.closed_loop import ReplayOutcome, load_models, sumo_version
from federated.replay.drivers import controller_for, is_physics
from federated.replay.recorded_stability import recorded_string_stability
from federated.replay.runs import Drive, drive_all
from federated.replay.safety import max_abs_jerk, min_time_to_collision, safety_metrics



def drive_from(leader: np.ndarray, speed0: float, gap0: float, accel0: float, model, seed: int) -> Drive:
    """One follower ``model`` drives behind ``leader`` from the recorded (speed0 m/s, gap0 m, accel0 m/s²), as
    the offline rollouts start (:mod:`federated.model.evaluation.recorded_scoring`); a wreck stops."""
    start = {"initial_gap": float(gap0), "initial_speed": float(speed0), "initial_accel": float(accel0)}
    if is_physics(model):
        return Drive(leader, "car", law=functools.partial(controller_for, model, seed), **start)
    return Drive(leader, "car", model=model, **start)


def _pooled_rmse(errors: list[np.ndarray]) -> float:
    e = np.concatenate(errors)
    return float(np.sqrt(np.mean(e * e)))


def combine_safety(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Safety metrics of several runs (segments) as one: minima, maxima, collision counts summed.

    ``first_collision`` is s from the start of the first segment that collided
    (``first_collision_segment``).
    """
    ttc = [p["min_ttc"] for p in parts if p["min_ttc"] is not None]
    hit = next(((i, p["first_collision"]) for i, p in enumerate(parts) if p["first_collision"] is not None), None)
    return {"min_gap": min(p["min_gap"] for p in parts), "min_ttc": min(ttc) if ttc else None,
            "collisions": sum(p["collisions"] for p in parts),
            "first_collision": None if hit is None else hit[1],
            "first_collision_segment": None if hit is None else hit[0],
            "max_abs_jerk": max(p["max_abs_jerk"] for p in parts)}


def recorded_safety(seg: Trace, dt: float) -> dict[str, Any]:
    """The recorded car's own safety metrics on one segment (collisions = onsets of gap < 0)."""
    below = seg.gap < 0.0
    onsets = np.flatnonzero(below & ~np.concatenate([[False], below[:-1]]))
    end = seg.gap.size if not onsets.size else int(onsets[0]) + 1
    return {"min_gap": float(seg.gap.min()),
            "min_ttc": min_time_to_collision(seg.gap[:end], seg.speed[:end], seg.leader_speed[:end]),
            "collisions": int(onsets.size), "first_collision": float(onsets[0] * dt) if onsets.size else None,
            "max_abs_jerk": max_abs_jerk(seg.speed[:end], dt)}


def file_drives(segments: list[Trace], model, dt: float, seed: int, window: float = WINDOW) -> list[Drive]:
    """The runs of one model on one file: per segment the whole segment, then its windows (if more than one)."""
    drives = []
    for seg in segments:
        drives.append(drive_from(seg.leader_speed, seg.speed[0], seg.gap[0], seg.accel[0], model, seed))
        parts = windows([seg], window, dt)
        if len(parts) > 1:
            drives += [drive_from(w.leader_speed, w.speed[0], w.gap[0], w.accel[0], model, seed) for w in parts]
    return drives


def file_metrics(segments: list[Trace], runs: list, dt: float, window: float = WINDOW) -> tuple[dict[str, Any], list[dict]]:
    """(metrics, per-segment traces {"speed", "gap", "first_collision"}) of one model on one file from
    the trajectories of :func:`file_drives`, in its order; the first run that failed raises its error."""
    for run in runs:
        if isinstance(run, Exception):
            raise run
    runs = iter(runs)
    whole_v, whole_g, safety, traces = [], [], [], []
    win_v, win_g, win_collisions, count = [], [], 0, 0
    for seg in segments:
        run = next(runs)
        whole_v.append(run.speed[:, 0] - seg.speed)
        whole_g.append(run.gap[:, 0] - seg.gap)
        safety.append(safety_metrics(run))
        traces.append({"speed": run.speed[:, 0], "gap": run.gap[:, 0],
                       "first_collision": safety[-1]["first_collision"]})
        parts = windows([seg], window, dt)
        if len(parts) == 1:  # the one window is the whole segment, from the same state: the same run
            win_v.append(whole_v[-1])
            win_g.append(whole_g[-1])
            win_collisions += len(run.collisions)
            count += 1
            continue
        for w in parts:
            part = next(runs)
            win_v.append(part.speed[:, 0] - w.speed)
            win_g.append(part.gap[:, 0] - w.gap)
            win_collisions += len(part.collisions)
            count += 1
    windows_entry = {"speed_rmse": _pooled_rmse(win_v), "gap_rmse": _pooled_rmse(win_g), "runs": count,
                     "collisions": win_collisions, "window": window}
    metrics = {"speed_rmse": windows_entry["speed_rmse"], "gap_rmse": windows_entry["gap_rmse"],
               "whole": {"speed_rmse": _pooled_rmse(whole_v), "gap_rmse": _pooled_rmse(whole_g)},
               "windows": windows_entry, "segments": len(segments),
               "samples": int(sum(s.speed.size for s in segments)), **combine_safety(safety)}
    return metrics, traces


def replay_file(segments: list[Trace], model, dt: float, seed: int,
                window: float = WINDOW) -> tuple[dict[str, Any], list[dict]]:
    """One model on one file (all its segments): (metrics, per-segment traces {"speed", "gap", "first_collision"}).

    ``window`` (s): length of the restarted windows (the module docstring). A run that
    fails raises its error (SimulationError, FloatingPointError).
    """
    return file_metrics(segments, drive_all(file_drives(segments, model, dt, seed, window), dt, seed), dt, window)


def file_model(model, segments: list[Trace]):
    """The model that drives a test file: a law per headway setting (``for_setting``) gives the file's own law."""
    if hasattr(model, "for_setting") and segments:
        return model.for_setting(segments[0].setting)
    return model


def replay_recorded(config_path: Path, progress: bool = True, before_runs=None) -> ReplayOutcome:
    """Every replay and string-stability check of a ``[recorded]`` experiment (nothing written).

    Every model file must belong to the config as it is now (its ``sim_hash`` and
    ``model_hash``, as :func:`federated.replay.closed_loop.replay_experiment` checks).
    ``before_runs()``: called once the inputs are checked, before the first run (a pre-flight).
    """
    setup = load_setup(config_path)
    exp = setup.experiment
    settings = setup.replay
    exp_dir = results_dir() / exp.name
    dt = exp.step_length
    cars, tests = read_segments(exp_dir / "data", "test")  # the test files alone
    models = load_models(exp_dir / "models", exp, settings.methods, setup, vehicles=cars)
    if before_runs is not None:
        before_runs()
    learned = [model for per_car in models.values() for model in per_car.values() if not is_physics(model)]
    # every (car, file, method): its whole segments and windows, all side by side (federated.replay.runs)
    drives, spans = [], {}
    for car, per_file in tests.items():
        for stem, segments in per_file.items():
            seed = pair_seed(exp.seed, car, stem)
            for method, per_car in models.items():
                these = file_drives(segments, file_model(per_car[car], segments), dt, seed)
                spans[(car, stem, method)] = (len(drives), len(these))
                drives += these
    bar = progress_bar(total=len(drives), desc=f"{exp.name} replay", unit="run", disable=not progress, file=sys.stderr)
    driven = drive_all(drives, dt, exp.seed, done=bar.update)
    bar.close()
    replay: dict = {m: {} for m in models}
    truth: dict = {}
    traces: dict = {}
    for car, per_file in tests.items():
        for stem, segments in per_file.items():
            truth.setdefault(car, {})[stem] = {**combine_safety([recorded_safety(s, dt) for s in segments]),
                                               "segments": len(segments),
                                               "samples": int(sum(s.speed.size for s in segments))}
            trace = {"segments": [{"start": s.start, "leader": s.leader_speed, "speed": s.speed, "gap": s.gap}
                                  for s in segments], "methods": {}}
            for method in models:
                first, count = spans[(car, stem, method)]
                try:
                    metrics, seg_traces = file_metrics(segments, driven[first:first + count], dt)
                except (SimulationError, FloatingPointError) as exc:  # a runaway model: a result too
                    replay[method].setdefault(car, {})[stem] = {"error": str(exc)}
                else:
                    replay[method].setdefault(car, {})[stem] = metrics
                    trace["methods"][method] = seg_traces
            traces.setdefault(car, {})[stem] = trace
    stability = recorded_string_stability(models, settings, dt, exp.seed, progress=progress,
                                          baseline=setup.prior_method)
    extra = {}
    if exp.network is not None:  # the AVs of a SUMO network: each method's models back in it (federated.replay.network)
        from federated.replay.network import network_replay
        extra["network"] = network_replay(exp, models, exp_dir / "data")
    any_learned = learned[0] if learned else None
    record = rounded({
        "experiment": exp.name,
        "kind": "recorded",
        "config_hash": exp.config_hash,
        "preset": None if any_learned is None else any_learned.features.preset,
        "inputs": [] if any_learned is None else list(any_learned.features.inputs),
        "step_length": dt,
        "seed": exp.seed,
        "sumo_version": sumo_version(),
        "methods": list(models),
        "vehicles": {c: {"class": "recorded", "test": list(tests.get(c, {}))} for c in cars},
        "scenarios": sorted({stem for per_file in tests.values() for stem in per_file}),
        "headline": f"{WINDOW:g} s windows, each from the recorded state",
        "initial_state": "the recorded speed and gap at the start of each segment / window; acceleration 0",
        "replay": replay,
        "true": truth,
        "string_stability": stability,
        **extra,
    })
    return ReplayOutcome(experiment=exp, record=record, runs=replay, traces=traces, setup=setup)
