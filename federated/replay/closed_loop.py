"""``make replay``: every learned model drives in SUMO, against its vehicle's true controller.

For each experiment config, each method with saved models (``models/<method>/<vehicle>.pt``),
each vehicle and each test scenario, two runs share one SUMO setup (the same leader
profile, road, step, initial speed and initial gap = the true class's equilibrium gap
v₀·τ* + δ*):

- truth: the vehicle's class through ``sim.sumo.controllers.LinearACC``, with the dataset's
  noise seed (``sim.datasets.generate.pair_seed``), i.e. the recorded run itself, re-driven; a
  native class (``model = "sumo"``) is stepped by SUMO itself (:mod:`federated.replay.truth`);
- replay: the learned model through :class:`federated.replay.learned_controller.LearnedController`.

Metrics per method / vehicle / scenario (``results/<exp>/replay.json``), SI units:

- ``speed_rmse``, ``gap_rmse``: √mean((x_replay − x_truth)²) over every step (m/s, m);
- ``min_gap`` (m, bumper to bumper; < 0 after a collision);
- ``min_ttc`` (s): min over closing steps (v > v_leader) of max(gap, 0)/(v − v_leader),
  null if the follower never closes in;
- ``collisions``: collision onsets SUMO itself detected (the engine polls
  ``getCollisions``; ``on_collision="record"``), ``first_collision`` (s) or null;
- ``max_abs_jerk`` (m/s³): max |Δ²v|/dt², from the speed trace (the same definition for
  every controller, what a 10 Hz speed log shows).

A collision is a result, not a failure: the collided vehicle becomes a wreck and stops
(:class:`WreckStop`); TTC and jerk cover the steps up to the first collision. A run SUMO
still cannot finish is recorded with its ``error`` message and no metrics.

String stability (see :mod:`sim.stability`): the analytic peak gain of every class, and
the empirical amplitude ratio of an 8-follower platoon behind the stability scenario
(default: the first test scenario whose profile is an oscillation), padded with a
settling cruise before and a tail after. True classes run noise-free (the check is of
the law, not of the noise); learned ``dynamic`` models run as 8 copies of the vehicle's
model, starting at the true class's equilibrium gap. A ``paper``-preset model (a static
leader-speed → speed map) has no dynamics to test and is skipped. A platoon that does not
complete (SUMO refuses to insert it, or it stops on an error) has no verdict: its entry is
``{"not_run": reason}``, and ``true_string_stable`` / ``matches_true`` of what depends on it
are null (:func:`federated.records.agreement`).

``[replay]`` table of the config (all optional): ``methods`` (list; default every method
with models), ``platoon_size`` (8), ``settle`` (s, 10), ``tail`` (s, 60),
``stability_scenario`` (profile name), ``tolerance`` (0.01: a ratio ≤ 1.01 is not
amplifying), ``sample`` (replay a seeded, family-stratified sample of that many vehicles,
:mod:`federated.replay.sample`; only their classes' platoons run; replay.json then has
``"sample"``).
"""
from __future__ import annotations

import dataclasses
import functools
import json
import logging
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from sim.base.progress import progress_bar
from sim.config.experiment import ConfigError, ExperimentConfig, VehicleClass
from sim.sumo.controllers import LinearACC
from sim.sumo.engine import SimulationError
from sim.datasets.generate import pair_seed
from sim.sumo.profiles import leader_speeds
from sim.datasets.recorder import results_dir
from sim.stability import class_stability, padded_leader

from federated import registry
from federated.config import PRIOR_KEYS, ReplaySettings, TrainSetup, load_setup, ordered_methods
from federated.model.driver_model import load_model
from federated.records import agreement, not_run, rounded, verdict
from federated.replay.safety import replay_metrics, safety_metrics
from federated.replay.runs import Drive, drive_all, platoon_verdicts
from federated.replay.sample import replay_vehicles, vehicle_families
from federated.replay.truth import is_native, native_platoon, native_run, start_gap

log = logging.getLogger("federated.replay.closed_loop")


class ReplayError(RuntimeError):
    """Replay cannot start (missing, damaged or stale models); the message names the file."""


class NothingToReplay(Exception):
    """The config has no test scenarios (``test = []``): there is nothing to replay."""


def _changed_keys(metrics_path: Path, setup: TrainSetup) -> str:
    """' ([model].x, [federated].y changed)' from metrics.json's settings, or ''."""
    try:
        settings = json.loads(metrics_path.read_text())["settings"]
        now = json.loads(json.dumps({"model": {**dataclasses.asdict(setup.model), "inputs": list(setup.features.inputs)},
                                     "federated": dataclasses.asdict(setup.fed)}))
        keys = [f"{t}.{k}" for t in ("model", "federated") for k in sorted(set(now[t]) | set(settings[t]))
                if k != "runner" and rounded(now[t].get(k)) != settings[t].get(k)]
        if setup.prior is not None:  # a [recorded] experiment: its prior keys live in [model] too
            prior = json.loads(json.dumps(setup.prior.record()))
            was = {k: v for k, v in settings.get("prior", {}).items() if k in PRIOR_KEYS}
            keys += [f"model.{k}" for k in sorted(set(prior) | set(was)) if rounded(prior.get(k)) != was.get(k)]
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    return f" ({', '.join(keys)} changed)" if keys else ""


def load_models(models_dir: Path, exp: ExperimentConfig, methods: tuple[str, ...] | None,
                setup: TrainSetup | None = None, vehicles=None) -> dict[str, dict[str, Any]]:
    """``{method: {vehicle: model}}`` from ``models/<method>/<vehicle>.pt``; every vehicle
    (of ``vehicles``, default all) must be there.

    ``vehicles``: the names to load (None: the config's; a recorded experiment's come from its
    manifest). Each file must belong to this experiment, vehicle and method and, given
    ``setup``, to the config as it is now (its ``sim_hash`` and ``model_hash``); else a
    ReplayError names the file, the mismatch and the command to rerun. An unknown or
    untrained method in ``methods`` (``[replay].methods``) is a ConfigError naming the key.
    """
    if not models_dir.is_dir():
        raise ReplayError(f"{models_dir}: no trained models (run `make train CONFIG={exp.path}` first)")
    found = sorted(p.name for p in models_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
    for method in methods or ():
        if method not in found:
            trained = ", ".join(ordered_methods(found)) or "none"
            if method not in (setup.table if setup is not None else registry.methods()):
                raise ConfigError(f"{exp.path}: replay.methods: unknown method {method!r} (trained: {trained})")
            raise ConfigError(f"{exp.path}: replay.methods: {method!r} was not trained (trained: {trained}); "
                              f"add it to [model].methods and rerun `make train CONFIG={exp.path}`")
    chosen = list(methods) if methods is not None else found
    if not chosen:
        raise ReplayError(f"{models_dir}: no method folders (run `make train CONFIG={exp.path}` first)")
    out: dict[str, dict[str, Any]] = {}
    for method in ordered_methods(chosen):
        out[method] = {}
        for vehicle in (exp.vehicles if vehicles is None else vehicles):
            path = models_dir / method / f"{vehicle}.pt"
            if not path.is_file():
                raise ReplayError(f"{path}: model file missing (method {method!r}, vehicle {vehicle!r}; "
                                  f"rerun `make train CONFIG={exp.path}`)")
            try:
                model = load_model(path, {"experiment": exp.name, "vehicle": vehicle, "method": method})
            except (ValueError, RuntimeError, KeyError, OSError) as exc:
                raise ReplayError(str(exc) if str(path) in str(exc) else f"{path}: cannot load model: {exc}") from None
            if setup is not None and model.about.get("sim_hash") != exp.sim_hash:
                raise ReplayError(f"{path}: trained on datasets of another version of {exp.path}'s simulation part; "
                                  f"rerun `make scenarios CONFIG={exp.path}` and `make train CONFIG={exp.path}`")
            if setup is not None and model.about.get("model_hash") != setup.model_hash:
                raise ReplayError(f"{path}: trained from another version of {exp.path}'s [model]/[federated] tables"
                                  f"{_changed_keys(models_dir.parent / 'metrics.json', setup)}; "
                                  f"rerun `make train CONFIG={exp.path}`")
            out[method][vehicle] = model
    return out


def stability_scenario(exp: ExperimentConfig, settings: ReplaySettings) -> str:
    """The profile the platoons drive behind: configured, else the first oscillation test scenario."""
    if settings.stability_scenario is not None:
        return settings.stability_scenario
    for name in exp.test:
        if exp.profiles[name].kind == "oscillation":
            return name
    return exp.test[0]


def noise_free(vc: VehicleClass) -> VehicleClass:
    return dataclasses.replace(vc, noise_gap=0.0, noise_speed=0.0)


@dataclass
class ReplayOutcome:
    """Everything replay computed for one experiment, before anything is written."""

    experiment: ExperimentConfig
    record: dict  # the content of replay.json
    runs: dict  # {method: {vehicle: {scenario: metrics}}} before rounding
    traces: dict  # {vehicle: {scenario: {"leader", "true", method...: {"speed", "gap"}}}}
    setup: TrainSetup | None = None  # the experiment's setup (its method table: the figures' roles and styles)


def replay_experiment(config_path: Path, progress: bool = True, before_runs=None) -> ReplayOutcome:
    """Run every replay and stability check of one experiment (nothing written).

    ``before_runs()``: called once the inputs are checked, before the first run (a pre-flight).
    """
    setup = load_setup(config_path)
    exp = setup.experiment
    settings = setup.replay
    if not exp.test:
        raise NothingToReplay(f"{exp.path}: test = []: no test scenarios, nothing to replay "
                              "(replay.json and the report left as they were)")
    exp_dir = results_dir() / exp.name
    chosen = replay_vehicles(exp, settings.sample)
    models = load_models(exp_dir / "models", exp, settings.methods, setup, chosen)
    if before_runs is not None:
        before_runs()
    dt = exp.step_length
    leaders = {s: leader_speeds(exp.profiles[s], dt) for s in exp.test}
    stab_name = stability_scenario(exp, settings)
    stab_leader, stab_start = padded_leader(leader_speeds(exp.profiles[stab_name], dt), dt,
                                            settings.settle, settings.tail)
    any_model = next(iter(next(iter(models.values())).values()))
    preset = any_model.features.preset
    dynamic_methods = [m for m, per_v in models.items() if all(mod.features.dynamic for mod in per_v.values())]
    class_names = exp.classes if settings.sample is None else list(dict.fromkeys(exp.vehicles[v].class_name
                                                                                 for v in chosen))
    runs = len(chosen) * len(exp.test) * (1 + len(models))
    checks = len(class_names) + len(dynamic_methods) * len(chosen)
    bar = progress_bar(total=runs + checks, desc=f"{exp.name} replay", unit="run", disable=not progress, file=sys.stderr)

    # every (vehicle, scenario): its truth run and one run per method, side by side (federated.replay.runs)
    drives, keys = [], []
    for vehicle in chosen:
        vc = exp.vehicle_class(vehicle)
        for scenario, leader in leaders.items():
            gap0 = start_gap(vc, leader[0])
            if not is_native(vc):  # a native class is stepped by SUMO itself, below
                seed = pair_seed(exp.seed, vehicle, scenario)  # the dataset's seed: truth run = recorded run
                drives.append(Drive(leader, vehicle, gap0, law=functools.partial(LinearACC, vc, seed=seed)))
                keys.append((vehicle, scenario, None))
            for method, per_vehicle in models.items():
                drives.append(Drive(leader, vehicle, gap0, model=per_vehicle[vehicle]))
                keys.append((vehicle, scenario, method))
    driven = dict(zip(keys, drive_all(drives, dt, exp.seed, done=bar.update)))

    truth_metrics: dict = {}
    replay: dict = {m: {} for m in models}
    traces: dict = {}
    for vehicle in chosen:
        vc = exp.vehicle_class(vehicle)
        for scenario, leader in leaders.items():
            if is_native(vc):
                truth = native_run(leader, vehicle, vc, dt, pair_seed(exp.seed, vehicle, scenario))
                bar.update()
            else:
                truth = driven[(vehicle, scenario, None)]
                if isinstance(truth, Exception):  # the true class itself failed: not a result
                    raise truth
            truth_metrics.setdefault(vehicle, {})[scenario] = safety_metrics(truth)
            trace = {"leader": {"speed": leader}, "true": {"speed": truth.speed[:, 0], "gap": truth.gap[:, 0]}}
            for method in models:
                run = driven[(vehicle, scenario, method)]
                if isinstance(run, Exception):  # a runaway model: a result too
                    replay[method].setdefault(vehicle, {})[scenario] = {"error": str(run)}
                else:
                    replay[method].setdefault(vehicle, {})[scenario] = replay_metrics(run, truth)
                    trace[method] = {"speed": run.speed[:, 0], "gap": run.gap[:, 0]}
            traces.setdefault(vehicle, {})[scenario] = trace

    def native(vc) -> dict:
        try:
            return native_platoon(stab_leader, vc, step_length=dt, measure_from=stab_start,
                                  followers=settings.platoon_size, seed=exp.seed, tolerance=settings.tolerance)
        except SimulationError as exc:
            return not_run(str(exc))

    # every platoon of copies, of a class's law or of a vehicle's learned model, side by side
    laws = [name for name in class_names if not is_native(exp.classes[name])]
    pairs = [(method, vehicle) for method in dynamic_methods for vehicle in models[method]]
    drives = ([Drive(stab_leader, "p", None, law=functools.partial(LinearACC, noise_free(exp.classes[name])),
                     followers=settings.platoon_size) for name in laws]
              + [Drive(stab_leader, "p", start_gap(exp.vehicle_class(vehicle), stab_leader[0]),
                       model=models[method][vehicle], followers=settings.platoon_size) for method, vehicle in pairs])
    verdicts = platoon_verdicts(drives, dt, exp.seed, stab_start, settings.tolerance, done=bar.update)
    empirical = dict(zip(laws, verdicts))
    classes: dict = {}
    for name in class_names:
        vc = exp.classes[name]
        if is_native(vc):  # no transfer function: the platoon SUMO steps is the verdict
            classes[name] = {"parameters": vc.as_dict(), "analytic": None, "empirical": native(vc)}
            bar.update()
        else:
            classes[name] = {"parameters": vc.as_dict(), "analytic": class_stability(vc).as_dict(),
                             "empirical": empirical[name]}
    learned: dict = {}
    for (method, vehicle), entry in zip(pairs, verdicts[len(laws):]):
        vc = exp.vehicle_class(vehicle)
        true_entry = classes[vc.name]["empirical"]
        entry.update({"class": vc.name, "true_string_stable": verdict(true_entry),
                      "matches_true": agreement(entry, true_entry)})
        learned.setdefault(method, {})[vehicle] = entry
    bar.close()

    record = rounded({
        "experiment": exp.name,
        "config_hash": exp.config_hash,
        "preset": preset,
        "inputs": list(any_model.features.inputs),
        "step_length": dt,
        "seed": exp.seed,
        "sumo_version": sumo_version(),
        "methods": list(models),
        "vehicles": {v: {"class": exp.vehicles[v].class_name, "train": list(exp.vehicles[v].train)} for v in chosen},
        **({"sample": sample_record(exp, chosen)} if settings.sample is not None else {}),
        "scenarios": list(exp.test),
        "initial_gap": "the true class's equilibrium gap v0*tau + delta, both runs",
        "replay": replay,
        "true": truth_metrics,
        "string_stability": {
            "scenario": stab_name,
            "platoon_size": settings.platoon_size,
            "settle": settings.settle,
            "tail": settings.tail,
            "tolerance": settings.tolerance,
            "classes": classes,
            "learned": learned,
        },
    })
    return ReplayOutcome(experiment=exp, record=record, runs=replay, traces=traces, setup=setup)


def sample_record(exp: ExperimentConfig, chosen: tuple[str, ...]) -> dict:
    """replay.json ``sample``: fleet size, the sample's size and its vehicles per family."""
    families = vehicle_families(exp)
    by_family: dict = {}
    for v in chosen:
        by_family.setdefault(families[v], []).append(v)
    return {"fleet_size": len(exp.vehicles), "size": len(chosen), "stratified_by": "family",
            "families": {f: vs for f, vs in sorted(by_family.items())}}


def sumo_version() -> str:
    try:
        return metadata.version("eclipse-sumo")
    except metadata.PackageNotFoundError:
        return "unknown"
