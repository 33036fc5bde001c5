"""``make replay``: every learned model drives in SUMO, against its vehicle's true controller.

For each experiment config, each method with saved models (``models/<method>/<vehicle>.pt``),
each vehicle and each test scenario, two runs share one SUMO setup (the same leader
profile, road, step, initial speed and initial gap = the true class's equilibrium gap
v₀·τ* + δ*):

- truth: the vehicle's class through ``sim.controllers.LinearACC``, with the dataset's
  noise seed (``sim.generate.pair_seed``), i.e. the recorded run itself, re-driven;
- replay: the learned model through :class:`federated.learned_controller.LearnedController`.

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
leader-speed → speed map) has no dynamics to test and is skipped.

``[replay]`` table of the config (all optional): ``methods`` (list; default every method
with models), ``platoon_size`` (8), ``settle`` (s, 10), ``tail`` (s, 60),
``stability_scenario`` (profile name), ``tolerance`` (0.01: a ratio ≤ 1.01 is not
amplifying).
"""
from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sim.atomic import replace_folder, write_atomic
from sim.config import ConfigError, ExperimentConfig, VehicleClass, load_config
from sim.controllers import LinearACC
from sim.engine import Follower, SimulationError, Trajectory, simulate
from sim.generate import pair_seed
from sim.profiles import ProfileError, leader_speeds
from sim.recorder import results_dir
from sim.stability import (
    EMPIRICAL_TOLERANCE,
    PLATOON_SIZE,
    class_stability,
    empirical_string_stability,
    padded_leader,
)

from federated import replay_report  # noqa: F401  (registers the report sections)
from federated.evaluate import rmse
from federated.learned_controller import LearnedController
from federated.models import load_model

log = logging.getLogger("federated.replay")

METHOD_ORDER = ("local", "local_mean", "pooled", "pooled_mean", "federated", "federated_mean",
                "personalized", "personalized_mean")


class ReplayError(RuntimeError):
    """Replay cannot start (missing models, bad model file); the message names the file."""


# ---------------------------------------------------------------------------------------
# [replay] settings
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ReplaySettings:
    """The ``[replay]`` table (see the module docstring)."""

    methods: tuple[str, ...] | None = None
    platoon_size: int = PLATOON_SIZE
    settle: float = 10.0
    tail: float = 60.0
    stability_scenario: str | None = None
    tolerance: float = EMPIRICAL_TOLERANCE


def parse_replay(raw: dict | None, exp: ExperimentConfig) -> ReplaySettings:
    """Validate ``[replay]``; errors name the file and the key."""
    raw = dict(raw or {})
    path = exp.path
    allowed = {f.name for f in dataclasses.fields(ReplaySettings)}
    for key in raw:
        if key not in allowed:
            raise ConfigError(f"{path}: replay.{key}: unknown key (allowed: {', '.join(sorted(allowed))})")
    d = ReplaySettings()
    methods = raw.get("methods", d.methods)
    if methods is not None:
        if not isinstance(methods, list) or not methods or not all(isinstance(m, str) and m for m in methods):
            raise ConfigError(f"{path}: replay.methods: must be a non-empty list of method names, got {methods!r}")
        methods = tuple(dict.fromkeys(methods))

    def number(key: str, lo: float, strict: bool) -> float:
        value = raw.get(key, getattr(d, key))
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or value < lo or (strict and value == lo):
            raise ConfigError(f"{path}: replay.{key}: must be a number {'>' if strict else '>='} {lo:g}, got {value!r}")
        return float(value)

    size = raw.get("platoon_size", d.platoon_size)
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ConfigError(f"{path}: replay.platoon_size: must be an integer >= 1, got {size!r}")
    scenario = raw.get("stability_scenario", d.stability_scenario)
    if scenario is not None and scenario not in exp.profiles:
        raise ConfigError(f"{path}: replay.stability_scenario: unknown profile {scenario!r} "
                          f"(profiles: {', '.join(exp.profiles)})")
    return ReplaySettings(methods=methods, platoon_size=size, settle=number("settle", 0.0, False),
                          tail=number("tail", 0.0, False), stability_scenario=scenario,
                          tolerance=number("tolerance", 0.0, False))


# ---------------------------------------------------------------------------------------
# metrics of one run
# ---------------------------------------------------------------------------------------

def min_time_to_collision(gap: np.ndarray, speed: np.ndarray, leader_speed: np.ndarray) -> float | None:
    """min over closing steps of max(gap, 0)/(v − v_leader) (s); None if never closing."""
    closing = np.asarray(speed, dtype=float) - np.asarray(leader_speed, dtype=float)
    mask = closing > 1e-9
    if not mask.any():
        return None
    return float(np.min(np.maximum(np.asarray(gap, dtype=float)[mask], 0.0) / closing[mask]))


def max_abs_jerk(speed: np.ndarray, dt: float) -> float:
    """max |v[k+1] − 2v[k] + v[k−1]|/dt² (m/s³)."""
    v = np.asarray(speed, dtype=float)
    if v.size < 3:
        return 0.0
    return float(np.max(np.abs(np.diff(v, n=2))) / dt**2)


def safety_metrics(traj: Trajectory, i: int = 0) -> dict[str, Any]:
    """min gap, min TTC, collisions, max |jerk| of follower ``i`` of a run.

    TTC and jerk cover the steps up to the first collision (after it the vehicle is a
    wreck, see :class:`WreckStop`); the minimum gap covers the whole run.
    """
    name = traj.follower_names[i]
    onsets = [c.time for c in traj.collisions if c.vehicle == name]
    end = traj.time.size if not onsets else int(round(min(onsets) / traj.step_length)) + 1
    return {
        "min_gap": float(traj.gap[:, i].min()),
        "min_ttc": min_time_to_collision(traj.gap[:end, i], traj.speed[:end, i], traj.predecessor_speed(i)[:end]),
        "collisions": len(onsets),
        "first_collision": min(onsets) if onsets else None,
        "max_abs_jerk": max_abs_jerk(traj.speed[:end, i], traj.step_length),
    }


def replay_metrics(replay: Trajectory, truth: Trajectory) -> dict[str, Any]:
    """Speed and gap RMSE against the truth run, plus the replay's own safety metrics."""
    return {
        "speed_rmse": rmse(replay.speed[:, 0], truth.speed[:, 0]),
        "gap_rmse": rmse(replay.gap[:, 0], truth.gap[:, 0]),
        **safety_metrics(replay),
    }


# ---------------------------------------------------------------------------------------
# one experiment
# ---------------------------------------------------------------------------------------

def ordered_methods(names) -> list[str]:
    names = list(names)
    return [m for m in METHOD_ORDER if m in names] + sorted(m for m in names if m not in METHOD_ORDER)


def load_models(models_dir: Path, exp: ExperimentConfig, methods: tuple[str, ...] | None) -> dict[str, dict[str, Any]]:
    """``{method: {vehicle: model}}`` from ``models/<method>/<vehicle>.pt``; every vehicle must be there."""
    if not models_dir.is_dir():
        raise ReplayError(f"{models_dir}: no trained models (run `make train CONFIG={exp.path}` first)")
    found = sorted(p.name for p in models_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
    chosen = list(methods) if methods is not None else found
    if not chosen:
        raise ReplayError(f"{models_dir}: no method folders (run `make train CONFIG={exp.path}` first)")
    out: dict[str, dict[str, Any]] = {}
    for method in ordered_methods(chosen):
        out[method] = {}
        for vehicle in exp.vehicles:
            path = models_dir / method / f"{vehicle}.pt"
            if not path.is_file():
                raise ReplayError(f"{path}: model file missing (method {method!r}, vehicle {vehicle!r})")
            try:
                out[method][vehicle] = load_model(path)
            except (ValueError, RuntimeError, KeyError, OSError) as exc:
                raise ReplayError(f"{path}: cannot load model: {exc}") from None
    return out


class WreckStop:
    """Wraps a controller: a follower whose gap has gone negative (it collided) stops dead.

    SUMO reports the collision and, with every safety check off, would let the follower
    drive on through its leader and off the end of the road, which ends the run with an
    error instead of a result. A collided vehicle is a wreck: from the step after the
    collision it stands still (speed 0) for the rest of the run. Followers behind it
    must brake for it or collide in turn.
    """

    def __init__(self, controller):
        self.controller = controller
        self.wrecked: np.ndarray | None = None
        self._any_wreck = False
        self._accel: np.ndarray | None = None  # set only once a follower is wrecked

    @property
    def accel(self):
        """Acceleration over the last step: the inner controller's until a wreck."""
        return self._accel if self._any_wreck else getattr(self.controller, "accel", None)

    def reset(self, state) -> None:
        self.controller.reset(state)
        self.wrecked = np.zeros(state.speed.shape, dtype=bool)
        self._any_wreck = False
        self._accel = None

    def command(self, state, dt: float) -> np.ndarray:
        speed = self.controller.command(state, dt)
        if not self._any_wreck and state.gap.min() >= 0.0:  # the hot path: one reduction a step
            return speed
        speed = np.asarray(speed, dtype=float)
        accel = getattr(self.controller, "accel", None)
        if accel is None or np.shape(accel) != speed.shape:
            accel = (speed - state.speed) / dt
        np.logical_or(self.wrecked, state.gap < 0.0, out=self.wrecked)
        self._any_wreck = True
        self._accel = np.where(self.wrecked, -np.asarray(state.speed) / dt, accel)
        return np.where(self.wrecked, 0.0, speed)

    def equilibrium_gap(self, speed):
        return self.controller.equilibrium_gap(speed)


def drive(leader: np.ndarray, vehicle: str, controller, initial_gap: float, dt: float, seed: int) -> Trajectory:
    """One follower behind the leader in SUMO; collisions recorded (a wreck stops)."""
    return simulate(leader, [Follower(vehicle, WreckStop(controller), initial_gap=initial_gap)], step_length=dt,
                    seed=seed, on_collision="record")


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

    record: dict
    traces: dict  # {vehicle: {scenario: {"leader", "true", method...: {"speed", "gap"}}}}
    figures: dict[str, bytes]


def replay_experiment(config_path: Path, progress: bool = True) -> ReplayOutcome:
    """Run every replay and stability check of one experiment (nothing written)."""
    exp = load_config(config_path)
    settings = parse_replay(exp.extra.get("replay"), exp)
    exp_dir = results_dir() / exp.name
    models = load_models(exp_dir / "models", exp, settings.methods)
    dt = exp.step_length
    leaders = {s: leader_speeds(exp.profiles[s], dt) for s in exp.test}
    stab_name = stability_scenario(exp, settings)
    stab_leader, stab_start = padded_leader(leader_speeds(exp.profiles[stab_name], dt), dt,
                                            settings.settle, settings.tail)
    any_model = next(iter(next(iter(models.values())).values()))
    preset = any_model.features.preset
    dynamic_methods = [m for m, per_v in models.items() if all(mod.features.dynamic for mod in per_v.values())]
    runs = len(exp.vehicles) * len(exp.test) * (1 + len(models))
    checks = len(exp.classes) + len(dynamic_methods) * len(exp.vehicles)
    bar = tqdm(total=runs + checks, desc=f"{exp.name} replay", unit="run", disable=not progress, file=sys.stderr)

    truth_metrics: dict = {}
    replay: dict = {m: {} for m in models}
    traces: dict = {}
    for vehicle in exp.vehicles:
        vc = exp.vehicle_class(vehicle)
        for scenario, leader in leaders.items():
            gap0 = float(vc.equilibrium_gap(float(leader[0])))
            seed = pair_seed(exp.seed, vehicle, scenario)  # the dataset's seed: truth run = recorded run
            truth = drive(leader, vehicle, LinearACC(vc, seed=seed), gap0, dt, seed)
            bar.update()
            truth_metrics.setdefault(vehicle, {})[scenario] = safety_metrics(truth)
            trace = {"leader": {"speed": leader}, "true": {"speed": truth.speed[:, 0], "gap": truth.gap[:, 0]}}
            for method, per_vehicle in models.items():
                try:
                    run = drive(leader, vehicle, LearnedController(per_vehicle[vehicle]), gap0, dt, seed)
                except (SimulationError, FloatingPointError) as exc:  # a runaway model: a result too
                    replay[method].setdefault(vehicle, {})[scenario] = {"error": str(exc)}
                else:
                    replay[method].setdefault(vehicle, {})[scenario] = replay_metrics(run, truth)
                    trace[method] = {"speed": run.speed[:, 0], "gap": run.gap[:, 0]}
                bar.update()
            traces.setdefault(vehicle, {})[scenario] = trace

    def platoon(controller, initial_gap=None) -> dict:
        try:
            result = empirical_string_stability(stab_leader, WreckStop(controller), step_length=dt,
                                                followers=settings.platoon_size, initial_gap=initial_gap,
                                                measure_from=stab_start, seed=exp.seed, tolerance=settings.tolerance)
        except (SimulationError, FloatingPointError) as exc:
            return {"error": str(exc), "string_stable": False}
        return result.as_dict()

    classes: dict = {}
    for name, vc in exp.classes.items():
        classes[name] = {"parameters": vc.as_dict(), "analytic": class_stability(vc).as_dict(),
                         "empirical": platoon(LinearACC(noise_free(vc)))}
        bar.update()
    learned: dict = {}
    for method in dynamic_methods:
        for vehicle, model in models[method].items():
            vc = exp.vehicle_class(vehicle)
            entry = platoon(LearnedController(model), float(vc.equilibrium_gap(float(stab_leader[0]))))
            true_verdict = classes[vc.name]["empirical"]["string_stable"]
            entry.update({"class": vc.name, "true_string_stable": true_verdict,
                          "matches_true": entry["string_stable"] == true_verdict})
            learned.setdefault(method, {})[vehicle] = entry
            bar.update()
    bar.close()

    record = _round({
        "experiment": exp.name,
        "config_hash": exp.config_hash,
        "preset": preset,
        "inputs": list(any_model.features.inputs),
        "step_length": dt,
        "seed": exp.seed,
        "sumo_version": _sumo_version(),
        "methods": list(models),
        "vehicles": {v: {"class": s.class_name, "train": list(s.train)} for v, s in exp.vehicles.items()},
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
    return ReplayOutcome(record=record, traces=traces, figures=_figures(exp, models, traces, replay, dt))


def _sumo_version() -> str:
    try:
        return metadata.version("eclipse-sumo")
    except metadata.PackageNotFoundError:
        return "unknown"


def _round(value, digits: int = 6):
    """Floats to ``digits`` significant digits, recursively (stable bytes for a seed)."""
    if isinstance(value, dict):
        return {str(k): _round(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_round(v, digits) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return float(f"{v:.{digits}g}") if math.isfinite(v) else None  # JSON has no inf/nan
    if isinstance(value, np.integer):
        return int(value)
    return value


# ---------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------

FIGURE_DIR = "replay"  # results/<exp>/figures/replay/<vehicle>__<scenario>.png


def figure_name(vehicle: str, scenario: str) -> str:
    return f"{FIGURE_DIR}/{vehicle}__{scenario}.png"


def _figures(exp: ExperimentConfig, models: dict, traces: dict, replay: dict, dt: float) -> dict[str, bytes]:
    """Per vehicle and test scenario: speed and gap, learned (every method) vs true.

    A collided run is marked with an x at its first collision and "(collided)" in the
    legend; the gap axis is cut at twice the true run's largest gap so that a wreck the
    leader drives away from does not flatten the rest.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = dict(zip(METHOD_ORDER, ("tab:red", "tab:orange", "tab:cyan", "tab:purple", "tab:blue", "tab:olive",
                                      "tab:green", "tab:pink")))
    out: dict[str, bytes] = {}
    for vehicle, per_scenario in traces.items():
        for scenario, trace in per_scenario.items():
            t = np.arange(trace["leader"]["speed"].size) * dt
            fig, (ax_v, ax_g) = plt.subplots(2, 1, figsize=(8, 5.6), sharex=True)
            fig.suptitle(f"{exp.name}: {vehicle} ({exp.vehicle_class(vehicle).name}) replayed on {scenario}")
            ax_v.plot(t, trace["leader"]["speed"], color="0.6", ls="--", lw=1, label="leader")
            for ax, key in ((ax_v, "speed"), (ax_g, "gap")):
                ax.plot(t, trace["true"][key], color="black", lw=3.5, alpha=0.35, label="true controller")
                for method in models:
                    if method not in trace:
                        continue
                    hit = replay[method][vehicle][scenario].get("first_collision")
                    label = method if hit is None else f"{method} (collided)"
                    ax.plot(t, trace[method][key], color=colours.get(method), lw=1.2,
                            ls="--" if method.endswith("_mean") else "-", label=label)
                    if hit is not None and key == "gap":
                        ax.plot([hit], [0.0], marker="x", ms=8, color=colours.get(method))
            ax_v.set_ylabel("speed (m/s)")
            ax_g.set_ylabel("gap (m)")
            ax_g.axhline(0.0, color="tab:red", lw=0.8, ls=":")
            lowest = min(float(np.min(trace[m]["gap"])) for m in trace if m != "leader")
            ax_g.set_ylim(min(-2.0, lowest), 2.0 * float(np.max(trace["true"]["gap"])))
            ax_g.set_xlabel("time (s)")
            ax_v.legend(fontsize=7, ncol=3, loc="best")
            fig.tight_layout()
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
            plt.close(fig)
            out[figure_name(vehicle, scenario)] = buf.getvalue()
    return out


# ---------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------

def write_outputs(exp_dir: Path, outcome: ReplayOutcome) -> None:
    """Figures (the replay folder swapped in whole), replay.json, then report.md."""

    def fill(staging: Path) -> None:
        for name, png in outcome.figures.items():
            write_atomic(staging / Path(name).relative_to(FIGURE_DIR), png)

    replace_folder(exp_dir / "figures" / FIGURE_DIR, fill)
    write_atomic(exp_dir / "replay.json", json.dumps(outcome.record, indent=1, sort_keys=True) + "\n")
    if (exp_dir / "metrics.json").is_file():
        from federated.report import write_report

        write_report(exp_dir)
    else:
        log.warning("%s: no metrics.json, report.md not rebuilt", exp_dir)


def replay_one(config_path: Path, progress: bool = True) -> Path:
    outcome = replay_experiment(Path(config_path), progress=progress)
    exp_dir = results_dir() / outcome.record["experiment"]
    write_outputs(exp_dir, outcome)
    return exp_dir


def replay_main(configs: Sequence[Path]) -> int:
    """CLI entry (``python -m federated replay``): 0 on success, 2 on bad input, 1 on a SUMO failure."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for path in configs:
        try:
            out = replay_one(Path(path))
        except (ConfigError, ProfileError, ReplayError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except SimulationError as exc:
            print(f"error: {path}: SUMO failed during replay: {exc}", file=sys.stderr)
            return 1
        print(f"{Path(path).stem}: wrote {out}/replay.json, figures/{FIGURE_DIR}/, report.md")
    return 0
