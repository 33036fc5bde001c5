"""Uncertainty scores of a Gaussian predictive on recorded test data (metrics.json ``uncertainty``).

A *Gaussian predictor* is anything with ``features`` (a
:class:`~federated.model.features.FeatureSpec`) and ``predict_dist(x_raw) -> (mean,
variance)`` in physical units, the variance that of an observation y (noise included):
every GP driver model (``GPDriverModel.predict_dist``), and any baseline wrapped in
:class:`~federated.model.kinds.residual_gaussian.ResidualGaussian` (mean = its law, variance =
its training residual variance). Nothing here knows which kind it scores.

One-step predictions (the test trajectory's (x, y) rows, :func:`features.training_pairs`):

- ``paper`` preset: the static prediction at every recorded leader speed, y = the
  recorded speed in the same row (m/s);
- ``dynamic`` preset: the next-step acceleration from the recorded state at row k,
  y = (v[k+1] − v[k])/dt (m/s², rows 0..T-2), i.e. the model's own training pairing.

Per point i with predictive N(μ_i, σ_i²), mean over the n points:

    NLPD       = (1/n) Σ ½ log(2π σ_i²) + (y_i − μ_i)² / (2σ_i²)       nats/point (units of y)
    coverage_p = (1/n) #{ |y_i − μ_i| ≤ z_p σ_i },   z_p = Φ⁻¹((1 + p)/2)
    width_p    = (1/n) Σ 2 z_p σ_i                                       units of y

Coverage above p: intervals too wide (under-confident); below p: too narrow
(over-confident). Dynamic preset also, on held-out test scenarios: the 5-95 % band of
S = 20 sampled rollouts (:mod:`federated.model.evaluation.sampled_rollout`) and the fraction of the
recorded speed inside it.

The rollout draws are AR(1) along time with ρ = :func:`residual_autocorrelation` of the
model on its own training trajectories (the lag-1 autocorrelation of its standardized
one-step residuals, clipped to [0, :data:`RHO_MAX`]; recorded as ``rollout.rho``).

Recorded experiments (:func:`score_recorded`): per (car, test file) the file's segments
pooled, one-step scores over all their rows, and the band of S sampled rollouts on every
:data:`WINDOW`-s window (``sim.recorded.calibration.windows``, each from the recorded state);
*inside* = the fraction of the recorded speed within the band over all windows' rows 1..T-1.
"""
from __future__ import annotations

from statistics import NormalDist

import numpy as np

from sim.datasets.trace import Trace
from sim.recorded.calibration import WINDOW, windows

from federated.model.features import training_pairs
from federated.model.evaluation.novelty import Novelty, fit_novelty
from federated.model.evaluation.sampled_rollout import RolloutBand, lockstep_track_rollouts, sampled_rollouts
from federated.model.gp.training import single_threaded, stream_seed

LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99)  # nominal coverages of the reliability diagram
ROLLOUT_VEHICLES = 24  # a fleet's vehicles with rollout bands (the band costs S rollouts each)
ROLLOUT_SAMPLES = 20  # sampled rollouts per (method, vehicle, scenario), dynamic preset (O(S·M²) a step)
RHO_ROWS = 4000  # at most this many training rows for a model's residual autocorrelation (one-step predictions)
RHO_MAX = 0.999  # ρ clipped to [0, RHO_MAX]


def z_value(level: float) -> float:
    """z_p = Φ⁻¹((1 + p)/2): the half-width of the central p interval in σ."""
    return NormalDist().inv_cdf(0.5 + level / 2.0)


def nlpd(mean: np.ndarray, var: np.ndarray, y: np.ndarray) -> float:
    """Mean negative log predictive density of y under N(mean, var), nats/point."""
    mean, var, y = (np.asarray(a, dtype=np.float64) for a in (mean, var, y))
    return float(np.mean(0.5 * np.log(2.0 * np.pi * var) + 0.5 * (y - mean) ** 2 / var))


def coverage(mean: np.ndarray, var: np.ndarray, y: np.ndarray, level: float) -> float:
    """Fraction of y inside the central ``level`` interval mean ± z_p·σ."""
    sd = np.sqrt(np.asarray(var, dtype=np.float64))
    return float(np.mean(np.abs(np.asarray(y, dtype=np.float64) - np.asarray(mean, dtype=np.float64)) <= z_value(level) * sd))


def interval_width(var: np.ndarray, level: float) -> float:
    """Mean width 2·z_p·σ of the central ``level`` intervals (units of y)."""
    return float(np.mean(2.0 * z_value(level) * np.sqrt(np.asarray(var, dtype=np.float64))))


def gaussian_scores(mean: np.ndarray, var: np.ndarray, y: np.ndarray) -> dict:
    """NLPD, 90/95 % coverage and width, and coverage at every level of :data:`LEVELS`."""
    return {
        "points": int(np.size(y)),
        "nlpd": nlpd(mean, var, y),
        "coverage_90": coverage(mean, var, y, 0.90),
        "coverage_95": coverage(mean, var, y, 0.95),
        "width_90": interval_width(var, 0.90),
        "width_95": interval_width(var, 0.95),
        "reliability": {f"{p:g}": coverage(mean, var, y, p) for p in LEVELS},
    }


NOVELTY_KEYS = ("nlpd", "coverage_90", "coverage_95", "width_95")  # the scores split by novelty


def novelty_record(mean: np.ndarray, var: np.ndarray, y: np.ndarray, novel: np.ndarray, threshold: float) -> dict:
    """The one-step scores of the familiar and of the novel rows apart (:mod:`federated.model.evaluation.novelty`).

    ``{"threshold": d*, "novel_fraction", "familiar": {"points", "nlpd", "coverage_90",
    "coverage_95", "width_95"}, "novel": {...}}`` (a part with no rows: ``{"points": 0}``).
    """
    out = {"threshold": float(threshold), "novel_fraction": float(np.mean(novel)) if novel.size else 0.0}
    for name, rows in (("familiar", ~novel), ("novel", novel)):
        n = int(rows.sum())
        part = gaussian_scores(mean[rows], var[rows], y[rows]) if n else {}
        out[name] = {"points": n, **{k: part[k] for k in NOVELTY_KEYS if n}}
    return out


def model_vehicles(models: dict) -> list[str]:
    """Every vehicle of ``{method: {vehicle: model}}``, in first-seen order."""
    return list(dict.fromkeys(v for per_vehicle in models.values() for v in per_vehicle))


def novelty_masks(novelty: Novelty, features, trajs) -> np.ndarray:
    """The novel rows of the one-step pairs of ``trajs``, pooled in order."""
    return np.concatenate([novelty.novel(training_pairs(features, t, t.step_length)[0]) for t in trajs])


def novelty_lines(models: dict, data, tests) -> dict:
    """(vehicle, test key) → (novel rows of the pooled one-step pairs, d*, features) for every vehicle of ``models``.

    One line a vehicle (:func:`federated.model.evaluation.novelty.fit_novelty`, its training files only),
    in the features of its first method; ``tests(vehicle_data)`` gives {key: [trajectories]},
    a key's trajectories pooled in order (a recorded test file's segments).
    """
    out = {}
    for vehicle in model_vehicles(models):
        features = next(per_vehicle[vehicle] for per_vehicle in models.values() if vehicle in per_vehicle).features
        line = fit_novelty(features, data.vehicles[vehicle])
        if line is not None:
            for key, trajs in tests(data.vehicles[vehicle]).items():
                out[vehicle, key] = (novelty_masks(line, features, trajs), line.threshold, features)
    return out


def _novel_for(lines: dict, vehicle: str, key: str, predictor) -> tuple[np.ndarray, float] | None:
    """(novel rows, d*) of :func:`novelty_lines` for ``predictor`` (None if it reads other features)."""
    got = lines.get((vehicle, key))
    return got[:2] if got is not None and got[2] == predictor.features else None


def one_step(predictor, traj: Trace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, variance, y) of the one-step predictions on a recorded trajectory (module docstring); a model
    per headway setting (``for_setting``) predicts by its model of the trajectory's ``setting``."""
    if hasattr(predictor, "for_setting"):
        predictor = predictor.for_setting(traj.setting)
    x, y = training_pairs(predictor.features, traj, traj.step_length)
    mean, var = predictor.predict_dist(x)
    return np.asarray(mean, dtype=np.float64), np.asarray(var, dtype=np.float64), y


def residual_autocorrelation(predictor, trajectories, max_rows: int = RHO_ROWS) -> float:
    """ρ: lag-1 autocorrelation of the standardized one-step residuals on ``trajectories``, in [0, RHO_MAX].

    ``trajectories`` are the model's own training trajectories (or segments; any iterable,
    nested lists flattened). Residual r_k = (y_k − μ_k)/σ_k of :func:`one_step`, demeaned
    per trajectory; pairs (r_k, r_{k+1}) never cross a trajectory boundary; ρ = Σ r_k r_{k+1}
    / √(Σ r_k² · Σ r_{k+1}²) over all pairs. At most ``max_rows`` rows: each trajectory's
    first ⌈max_rows / n⌉ rows (n trajectories). 0 for a paper-preset model or too few rows.
    """
    if not predictor.features.dynamic:
        return 0.0
    flat: list = []
    stack = list(trajectories)[::-1]
    while stack:
        t = stack.pop()
        if isinstance(t, (list, tuple)):
            stack.extend(list(t)[::-1])
        else:
            flat.append(t)
    if not flat:
        return 0.0
    per = max(3, -(-int(max_rows) // len(flat)))
    num = den_a = den_b = 0.0
    for t in flat:
        n = min(t.speed.size, per + 1)  # n rows → n − 1 one-step pairs
        if n < 3:
            continue
        mean, var, y = one_step(predictor, t.window(0, n))
        r = (y - mean) / np.sqrt(var)
        r = r - r.mean()
        num += float(np.dot(r[:-1], r[1:]))
        den_a += float(np.dot(r[:-1], r[:-1]))
        den_b += float(np.dot(r[1:], r[1:]))
    if den_a <= 0.0 or den_b <= 0.0:
        return 0.0
    return float(np.clip(num / np.sqrt(den_a * den_b), 0.0, RHO_MAX))


def rollout_band(predictor, traj: Trace, samples: int, seed: int, rho: float = 0.0) -> RolloutBand:
    """The sampled-rollout band along a recorded trajectory, from its recorded initial state."""
    return sampled_rollouts(predictor, traj.leader_speed, traj.leader_accel, traj.step_length,
                            speed0=float(traj.speed[0]), gap0=float(traj.gap[0]), accel0=float(traj.accel[0]),
                            samples=samples, seed=seed, rho=rho)


def score_predictor(predictor, traj: Trace, seed: int, samples: int = ROLLOUT_SAMPLES,
                    rollout: bool = True, rho: float = 0.0, band: RolloutBand | None = None,
                    novel: tuple[np.ndarray, float] | None = None) -> tuple[dict, tuple | None]:
    """One (predictor, test trajectory): its score record and a speed band (low, mid, high) for figures.

    Band: dynamic preset, the 5/50/95 % quantiles of the sampled rollouts (None without
    ``rollout``; AR(1) draws with ``rho``; ``band`` the rollouts already run, e.g. in lockstep
    with other methods, else :func:`rollout_band`); paper preset, the one-step mean ± 2σ (the
    static map's speeds). ``novel``: (the novel rows of the one-step pairs, d*), the scores of
    familiar and novel rows apart under ``"novelty"`` (:func:`novelty_record`).
    """
    mean, var, y = one_step(predictor, traj)
    record = {"one_step": gaussian_scores(mean, var, y)}
    if novel is not None:
        record["novelty"] = novelty_record(mean, var, y, *novel)
    if predictor.features.dynamic:
        if not rollout:
            return record, None
        if band is None:
            band = rollout_band(predictor, traj, samples, seed, rho)
        record["rollout"] = {"samples": samples, "rho": float(rho), "inside_5_95": band.inside(traj.speed),
                             "width_5_95": band.mean_width()}
        return record, (band.low, band.median, band.high)
    sd = np.sqrt(var)
    return record, (mean - 2.0 * sd, mean, mean + 2.0 * sd)


def rollout_vehicles(names, cap: int = ROLLOUT_VEHICLES) -> set[str]:
    """At most ``cap`` of ``names``, evenly spaced in sorted order (all when there are ≤ cap)."""
    names = sorted(names)
    if len(names) <= cap:
        return set(names)
    return {names[i] for i in np.unique(np.round(np.linspace(0, len(names) - 1, cap)).astype(int))}


@single_threaded()  # the variance's triangular solves: one thread is fastest on a shared machine
def score_models(models: dict, data, seed: int, samples: int = ROLLOUT_SAMPLES,
                 rollouts: str = "held_out") -> tuple[dict, dict]:
    """``{method: {vehicle: {scenario: record}}}`` over every test scenario, and the bands alike.

    ``models`` is ``{method: {vehicle: Gaussian predictor}}`` (what ``make train`` holds);
    the rollout seed of (method, vehicle, scenario) comes from ``seed`` alone
    (:func:`federated.model.gp.training.stream_seed`), independent of run order. Sampled
    rollouts (dynamic preset) run on the vehicle's held-out test scenarios (``rollouts=
    "held_out"``, not among its training scenarios: a rollout band costs O(S·M²) a step,
    and on its own training data a model's band says little) or on all (``"all"``), for at
    most :data:`ROLLOUT_VEHICLES` vehicles of a fleet (:func:`rollout_vehicles`; the
    one-step scores cover every vehicle). Each (method, vehicle)'s rollout ρ is
    :func:`residual_autocorrelation` on the vehicle's training trajectories (``rollout.rho``).
    A scenario's methods step together (:func:`~federated.model.evaluation.sampled_rollout.lockstep_track_rollouts`;
    each method's band bit-identical to its own :func:`rollout_band`).
    """
    if rollouts not in ("held_out", "all"):
        raise ValueError(f"rollouts must be 'held_out' or 'all', got {rollouts!r}")
    banded = rollout_vehicles(data.vehicles)

    def sampled(vehicle: str, scenario: str) -> bool:
        return vehicle in banded and (rollouts == "all" or scenario not in data.vehicles[vehicle].train)

    rhos: dict = {}  # (method, vehicle) → ρ, on the vehicle's training trajectories
    runs: dict = {}  # (method, vehicle, scenario) → RolloutBand: a scenario's methods step together
    for vehicle in model_vehicles(models):
        methods = [m for m in models if vehicle in models[m] and models[m][vehicle].features.dynamic]
        for scenario, traj in sorted(data.vehicles[vehicle].test.items()):
            if not methods or not sampled(vehicle, scenario):
                continue
            for m in methods:
                if (m, vehicle) not in rhos:
                    rhos[m, vehicle] = residual_autocorrelation(models[m][vehicle], data.vehicles[vehicle].train_trajectories())
            seeds = [stream_seed(seed, f"{m}/{vehicle}", 0, f"rollout/{scenario}") for m in methods]
            together = lockstep_track_rollouts([models[m][vehicle] for m in methods], [traj], traj.step_length,
                                               samples, seeds, [rhos[m, vehicle] for m in methods])
            runs.update(((m, vehicle, scenario), b[0]) for m, b in zip(methods, together))
    novel = novelty_lines(models, data, lambda vd: {s: [t] for s, t in vd.test.items()})
    scores: dict = {}
    bands: dict = {}
    for method, per_vehicle in models.items():
        for vehicle, predictor in per_vehicle.items():
            for scenario, traj in sorted(data.vehicles[vehicle].test.items()):
                s = stream_seed(seed, f"{method}/{vehicle}", 0, f"rollout/{scenario}")
                record, band = score_predictor(predictor, traj, s, samples, rollout=sampled(vehicle, scenario),
                                               rho=rhos.get((method, vehicle), 0.0),
                                               band=runs.get((method, vehicle, scenario)),
                                               novel=_novel_for(novel, vehicle, scenario, predictor))
                scores.setdefault(method, {}).setdefault(vehicle, {})[scenario] = record
                bands.setdefault(method, {}).setdefault(vehicle, {})[scenario] = band
    return scores, bands


def recorded_file_record(predictor, segments, wins, bands, samples: int, window: float,
                         rho: float = 0.0, novel: tuple[np.ndarray, float] | None = None) -> tuple[dict, tuple]:
    """One (predictor, test file): its score record and a band (time, speed, low, mid, high) of segment 0.

    ``wins`` the file's ``window``-s windows (``sim.recorded.calibration.windows`` of ``segments``),
    ``bands`` their sampled-rollout bands. ``{"one_step": gaussian_scores over every row of
    every segment, "rollout": {"samples", "window" s, "windows", "inside_5_95", "width_5_95"
    m/s, "rho"}}``, the band's rows 1..T-1 of every window pooled.
    """
    parts = [one_step(predictor, t) for t in segments]
    mean, var, y = (np.concatenate([p[i] for p in parts]) for i in range(3))
    inside = np.concatenate([(w.speed[1:] >= b.low[1:]) & (w.speed[1:] <= b.high[1:]) for w, b in zip(wins, bands)])
    width = np.concatenate([b.high[1:] - b.low[1:] for b in bands])
    record = {"one_step": gaussian_scores(mean, var, y),
              "rollout": {"samples": samples, "rho": float(rho), "window": window, "windows": len(wins),
                          "inside_5_95": float(np.mean(inside)), "width_5_95": float(np.mean(width))}}
    if novel is not None:
        record["novelty"] = novelty_record(mean, var, y, *novel)
    n0 = len(windows(segments[:1], window, segments[0].step_length))  # segment 0's windows come first
    low, mid, high = (np.concatenate([getattr(b, q) for b in bands[:n0]]) for q in ("low", "median", "high"))
    return record, (segments[0].time, segments[0].speed, low, mid, high)


@single_threaded()
def score_recorded(models: dict, data, seed: int, samples: int = ROLLOUT_SAMPLES,
                   window: float = WINDOW) -> tuple[dict, dict]:
    """:func:`score_models` for a ``[recorded]`` experiment: ``{method: {car: {test file: record}}}`` and the bands.

    The segments of a test file are pooled (:func:`recorded_file_record`); every test file
    is held out (never a training file), so every entry has its sampled-rollout band. The
    windows of all a car's test files roll out in one batch, seeded by
    ``stream_seed(seed, "<method>/<car>", 0, "rollout/recorded")``, AR(1) draws with ρ =
    :func:`residual_autocorrelation` on the car's training segments; all of a car's methods
    step together (:func:`~federated.model.evaluation.sampled_rollout.lockstep_track_rollouts`, each
    method's bands bit-identical to its own batch).
    """
    runs = {}  # (method, car) → the bands of every window of the car's test files, in order
    rhos = {}
    wins_of = {}  # car → {test file: its windows}, for the rollouts and the records alike
    for car in model_vehicles(models):
        methods = [m for m in models if car in models[m]]
        wins_of[car] = {stem: windows(segs, window, data.step_length)
                        for stem, segs in data.vehicles[car].segments("test").items()}
        flat = [w for wins in wins_of[car].values() for w in wins]
        train = data.vehicles[car].segments("train")
        for m in methods:
            rhos[m, car] = residual_autocorrelation(models[m][car], [train[k] for k in sorted(train)])
        seeds = [stream_seed(seed, f"{m}/{car}", 0, "rollout/recorded") for m in methods]
        banded = lockstep_track_rollouts([models[m][car] for m in methods], flat, data.step_length, samples, seeds,
                                         [rhos[m, car] for m in methods])
        runs.update(((m, car), iter(b)) for m, b in zip(methods, banded))
    novel = novelty_lines(models, data, lambda vd: vd.segments("test"))
    scores: dict = {}
    bands: dict = {}
    for method, per_car in models.items():
        for car, predictor in per_car.items():
            wins = wins_of[car]
            for stem, segs in data.vehicles[car].segments("test").items():
                own = [next(runs[method, car]) for _ in wins[stem]]
                record, band = recorded_file_record(predictor, segs, wins[stem], own, samples, window, rhos[method, car],
                                                    _novel_for(novel, car, stem, predictor))
                scores.setdefault(method, {}).setdefault(car, {})[stem] = record
                bands.setdefault(method, {}).setdefault(car, {})[stem] = band
    return scores, bands
