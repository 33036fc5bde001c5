"""A car's Eq. 1-2 law conditioned on the ACC headway setting, the fleet teaching the settings a car never drove.

A production ACC's headway setting changes where it wants to be, not how it gets there. So
one setting scales the desired distance of the car's law (:func:`sim.recorded.calibration.scaled_theta`):

    d*_s(v) = λ_{v,s}·(v·τ*_v + δ*_v),   λ_{v,ref} = 1,

with k_s, k_v, τ*, δ*, τ_a the car's own (one fit over all its training files,
:func:`sim.recorded.calibration.calibrate_scaled`) and one log λ_{v,s} per setting s it drove beside
the reference (the lowest setting the fleet drove; exp3: short). One scalar a setting, not
free (τ*, δ*) per setting: τ* and δ* trade off against each other within one file, their
ratio is not what a setting changes. Segments whose setting is unknown (OpenACC's "mixed"
tests) join the fit with a log λ of their own (a nuisance: never shared, never used to predict).

The fleet (only parameters travel, as :mod:`federated.model.kinds.fleet_law`): each car sends its
log λ_{v,s} and the training steps n_{v,s} it drove in s; one FedAvg gives

    log λ̄_s = Σ_v α_{v,s}·log λ_{v,s},   α_{v,s} = n_{v,s} / Σ_u n_{u,s}.

``calibrated_setting`` drives, for a segment of setting s (:func:`resolve`): the car's own
λ_{v,s} if it drove s in training ("own"); the fleet's λ̄_s if it did not ("fleet"); a
setting no car drove (medium in exp3) the log-linear interpolation between the nearest lower and
higher settings known to the car ("interpolated"); an unknown setting, or one with no known
neighbour on both sides, the car's calibrated law (``calibrated``, "fallback").

The law's parameters are poorly identified one by one (τ* and δ* trade off within a file),
so each car's fit is then pulled toward the fleet's, as ``personalized_calibrated`` pulls the
calibrated law (:mod:`federated.model.kinds.fleet_law`): with θ̄ the FedAvg of the cars' θ
(:func:`fleet_theta`, weights their training steps) and λ̄_s the fleet's scales, the car refits

    min cost(θ, λ) + ω·(‖φ − φ̄‖² + Σ_s (log λ_{v,s} − log λ̄_s)²),   φ = log(θ + SHIFT)

over the known settings s it drove (its unknown group stays free); ω = 0 the car's own fit,
ω = inf the fleet's law. ω is one fleet value chosen on training files only
(:func:`omega_table` with :func:`federated.model.kinds.fleet_law.choose_omega`): two folds per
car, its training files alternately held out; the fold's fit and the fold's fleet (the other
cars' fits and the fold fit) give the fold law at each ω, and every held-out file of a known
setting is rolled out in 60 s windows by the fold law of its setting (:func:`resolve`: own, or
the fleet's when the fold holds out the car's only files of it). The fleet's λ̄ that an unseen
setting takes are those of the unpulled fits (what the cars sent). What these folds do not hold
out, as :mod:`federated.model.kinds.fleet_law`'s: the other cars' fits come from all their training
files, which may hold the same platoon run as the held-out file (exp3's one long training file is
one run), and the fold fits start from the car's fit on all its training files (warm starts).

Whether a car's unseen setting takes the fleet's λ̄_s or the car's reference law (λ = 1) is
chosen on training files only (:func:`transfer_table`, :func:`choose_transfer`): for every
car that drove a setting s beside the reference, all its files of s are held out, its law
refitted on the rest, and the held-out files scored in 60 s windows with the fleet's λ̄_s (the
other cars' FedAvg, this car left out) and with λ = 1. What a fold does not hold out: the
refit starts from the car's fit on all its training files (warm start, for time), and the
other cars' λ come from their own training files, which may hold the same platoon run.
Test files are never read here.
"""
from __future__ import annotations

import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from sim.config.experiment import VehicleClass
from sim.recorded.calibration import (PARAMS, WINDOW, calibrate_scaled, effect_index, params_of, rollout_windows, score,
                                     scaled_theta, vehicle_class, windows)
from sim.recorded.settings import SETTINGS, rank

from federated.data import VehicleData
from federated.model.folds import training_folds
from federated.model.kinds.fleet_law import OMEGAS, choose_omega, fleet_prior, pooled_scores
from federated.model.kinds.physics_model import PhysicsDriverModel, one_step_residual

METHOD = "calibrated_setting"
UNKNOWN = "unknown"  # the group of segments whose setting the recording does not say
LAW_FORMS = {"distance": "d*_s = lambda_s (v tau* + delta*)", "time_gap": "d*_s = lambda_s v tau* + delta*"}  # per effect
SOURCES = ("own", "fleet", "interpolated", "reference", "fallback")


def group_of(traj) -> str:
    """The fit group of a trajectory: its setting, or :data:`UNKNOWN`."""
    s = getattr(traj, "setting", None)
    return UNKNOWN if s is None else s


def grouped(trajs: Sequence) -> dict[str, list]:
    """group → trajectories, in the given order."""
    out: dict[str, list] = {}
    for t in trajs:
        out.setdefault(group_of(t), []).append(t)
    return out


def reference_setting(vehicles: Mapping[str, VehicleData]) -> str | None:
    """The lowest setting (:data:`sim.recorded.settings.SETTINGS` order) any car drove in training; None: no setting known."""
    seen = {t.setting for vd in vehicles.values() for t in vd.train.values() if t.setting is not None}
    return min(seen, key=rank) if seen else None


@dataclass(frozen=True)
class CarFit:
    """A car's setting-aware fit: θ (6,) at the reference setting, log λ per group it drove, steps per group."""

    theta: np.ndarray
    log_scales: dict[str, float]
    steps: dict[str, int]

    def own(self) -> dict[str, float]:
        """log λ of the known settings the car drove (the unknown group left out)."""
        return {g: v for g, v in self.log_scales.items() if g != UNKNOWN}


def fit_car(trajs: Sequence, dt: float, init: Sequence[float], reference: str, *, lag: bool = True,
            fleet: Mapping[str, float] | None = None, effect: str = "distance",
            prior: Sequence[float] | None = None, omega: float = 0.0) -> CarFit:
    """The car's law and its log λ per group (:func:`sim.recorded.calibration.calibrate_scaled`; ``effect``
    what λ scales, :data:`sim.recorded.calibration.SETTING_EFFECTS`).

    The reference group is fixed at λ = 1. A car that never drove the reference fixes its
    lowest known setting at the fleet's log λ̄ (``fleet``; 0 when the fleet has none), so θ stays
    the law at the reference. ``prior`` θ̄ with ``omega`` ω > 0: the fit is pulled toward the fleet,
    ω·(‖φ − φ̄‖² + Σ_s (log λ_s − log λ̄_s)²) over θ and the known settings' log λ (``fleet`` the λ̄)."""
    groups = grouped(trajs)
    known = sorted((g for g in groups if g != UNKNOWN), key=rank)
    fixed = {}
    if reference in groups:
        fixed[reference] = 0.0
    elif known:
        fixed[known[0]] = float((fleet or {}).get(known[0], 0.0))
    elif UNKNOWN in groups:
        fixed[UNKNOWN] = 0.0  # nothing known: the unknown group is the reference
    free = [g for g in groups if g not in fixed]
    pull = {} if prior is None or omega <= 0 else dict(prior=prior, prior_weight=omega, prior_scales=dict(fleet or {}))
    theta, logs, _ = calibrate_scaled(groups, dt, init, free=free, fixed=fixed, lag=lag, effect=effect, **pull)
    steps = {g: int(sum(t.speed.size - 1 for t in ts)) for g, ts in groups.items()}
    return CarFit(theta, logs, steps)


def fleet_scales(fits: Mapping[str, CarFit], reference: str) -> dict[str, float]:
    """setting → log λ̄_s, the FedAvg of the cars' own log λ_{v,s} weighted by their steps in s (reference: 0)."""
    out = {reference: 0.0}
    settings = sorted({s for f in fits.values() for s in f.own()} - {reference}, key=rank)
    for s in settings:
        cars = [c for c in sorted(fits) if s in fits[c].own()]
        w = np.array([fits[c].steps[s] for c in cars], dtype=np.float64)
        out[s] = float(np.sum(w * np.array([fits[c].log_scales[s] for c in cars])) / w.sum())
    return out


def fleet_theta(fits: Mapping[str, CarFit]) -> np.ndarray:
    """θ̄ (6,) at the reference: :func:`federated.model.kinds.fleet_law.fleet_prior` of the cars' θ, each
    weighted by all its training steps."""
    return fleet_prior({c: f.theta for c, f in fits.items()}, {c: sum(f.steps.values()) for c, f in fits.items()})


def personalized(fit: CarFit, prior: np.ndarray, fleet: Mapping[str, float], omega: float, trajs: Sequence,
                 dt: float, reference: str, *, lag: bool = True, effect: str = "distance") -> CarFit:
    """The car's fit pulled toward the fleet with weight ω (0: ``fit`` itself; inf: the fleet's θ̄ and log λ̄
    at every known setting, the unknown group's own log λ kept), warm-started from ``fit``."""
    if omega == 0:
        return fit
    if np.isinf(omega):
        logs = {g: (float(fleet[g]) if g in fleet else v) for g, v in fit.log_scales.items()}
        return CarFit(np.asarray(prior, dtype=np.float64), logs, fit.steps)
    return fit_car(trajs, dt, fit.theta, reference, lag=lag, fleet=fleet, effect=effect, prior=prior, omega=omega)


def _own(fit: CarFit, reference: str, drove_reference: bool) -> dict[str, float]:
    """The known settings' log λ a fit drives with (its reference at 0 if the car drove the reference)."""
    return {reference: 0.0, **fit.own()} if drove_reference else fit.own()


def omega_table(vehicles: Mapping[str, VehicleData], fits: Mapping[str, CarFit], dt: float, reference: str,
                use_fleet: bool, omegas: Sequence[float] = OMEGAS, *, lag: bool = True,
                effect: str = "distance") -> dict[str, dict[float, dict]]:
    """car → ω → pooled window scores of its held-out training files (:func:`federated.model.folds.training_folds`,
    two folds); each held-out file of a known setting rolled out by the fold law of its setting
    (:func:`resolve`); files of an unknown setting are not scored (they drive the calibrated law, whatever ω)."""
    out = {}
    for car in sorted(vehicles):
        others = {c: f for c, f in fits.items() if c != car}
        runs: dict[float, list] = {w: [] for w in omegas}
        for _, train, held in training_folds(vehicles[car], parts=2):
            held = [t for t in held if t.setting is not None]
            if not held:
                continue
            drove_ref = any(group_of(t) == reference for t in train)
            own0 = fit_car(train, dt, fits[car].theta, reference, lag=lag, fleet=fleet_scales(others, reference),
                           effect=effect)  # warm start: the car's fit on all its training files
            fold = {**others, car: own0}
            fleet, prior = fleet_scales(fold, reference), fleet_theta(fold)
            fit = own0
            for w in omegas:  # the ω path: each ω warm-started from the previous one's fit
                fit = personalized(fit, prior, fleet, w, train, dt, reference, lag=lag, effect=effect)
                own = _own(fit, reference, drove_ref)
                for s in dict.fromkeys(t.setting for t in held):
                    log, _ = resolve(s, own, fleet, use_fleet)
                    if log is not None:
                        vc = vehicle_class(car, scaled_theta(fit.theta, log, effect), lag)
                        runs[w].append(score(vc, [t for t in held if t.setting == s], dt, WINDOW))
        if all(runs.values()):
            out[car] = {w: pooled_scores(rs) for w, rs in runs.items()}
    return out


def resolve(setting: str | None, own: Mapping[str, float], fleet: Mapping[str, float],
            use_fleet: bool = True) -> tuple[float | None, str]:
    """(log λ, source) of a segment of ``setting`` for a car (module docstring); log λ None = the car's
    calibrated law. ``own`` the car's log λ (its reference 0 included), ``fleet`` the fleet's;
    ``use_fleet`` False: an unseen setting the fleet drove takes the car's reference law (0, "reference")."""
    if setting is None:
        return None, "fallback"
    if setting in own:
        return float(own[setting]), "own"
    if setting in fleet:
        return (float(fleet[setting]), "fleet") if use_fleet else (0.0, "reference")
    known = {**({s: v for s, v in fleet.items()} if use_fleet else {}), **own}
    lower = [s for s in known if rank(s) < rank(setting)]
    upper = [s for s in known if rank(s) > rank(setting)]
    if not lower or not upper:
        return None, "fallback"
    a, b = max(lower, key=rank), min(upper, key=rank)
    t = (rank(setting) - rank(a)) / (rank(b) - rank(a))
    return float((1 - t) * known[a] + t * known[b]), "interpolated"


def by_setting(tracks: Sequence, roll) -> list:
    """``roll(setting, its tracks)`` once for each setting among ``tracks`` (in order of first appearance, one
    batch a setting), the results put back in track order: how every model per setting is rolled out."""
    out: list = [None] * len(tracks)
    for setting in dict.fromkeys(t.setting for t in tracks):
        idx = [i for i, t in enumerate(tracks) if t.setting == setting]
        for i, r in zip(idx, roll(setting, [tracks[i] for i in idx])):
            out[i] = r
    return out


class SettingLawModel(PhysicsDriverModel):
    """A car's law per headway setting (``calibrated_setting``): each track is rolled out by the class of its
    ``setting`` (:meth:`for_setting`), and so is each trajectory's one-step predictive in scoring
    (:func:`federated.model.evaluation.uncertainty.one_step`); ``residual_std`` is that of every training
    trajectory under its own setting's law
    (:func:`~federated.model.kinds.physics_model.one_step_residual`). Without a setting (``predict_dist``
    on bare rows, ``vehicle_class``) the model is its fallback, the car's calibrated law."""

    kind = "linear_acc_setting"

    def __init__(self, fallback: VehicleClass, step_length: float, theta: Sequence[float] = (),
                 log_scales: Mapping[str, float | None] | None = None, sources: Mapping[str, str] | None = None,
                 residual_std: float = 0.0, features=None, effect: str = "distance"):
        super().__init__(fallback, step_length, residual_std, features)
        self.theta = np.asarray(theta, dtype=np.float64)
        self.log_scales = dict(log_scales or {})
        self.sources = dict(sources or {})
        effect_index(effect)  # a known effect, or ValueError
        self.effect = effect  # what λ scales (sim.recorded.calibration.SETTING_EFFECTS)

    def class_for(self, setting: str | None):
        """The class that drives a segment of ``setting`` (the fallback for one it has no law for)."""
        log = self.log_scales.get(setting) if setting is not None else None
        if log is None:
            return self.vehicle_class
        return vehicle_class(self.vehicle_class.name, scaled_theta(self.theta, log, self.effect),
                             self.vehicle_class.actuator_lag > 0)

    def for_setting(self, setting: str | None) -> PhysicsDriverModel:
        """The plain law of one setting (what the replay drives)."""
        return PhysicsDriverModel(self.class_for(setting), self.step_length, self.residual_std, self.features)

    def rollout(self, tracks: Sequence, window: float = np.inf):
        """:meth:`PhysicsDriverModel.rollout`, each track by the class of its setting, results in track order."""
        return by_setting(windows(tracks, window, self.step_length),
                          lambda s, group: rollout_windows(self.class_for(s), group, self.step_length, np.inf))

    def to_payload(self) -> dict:
        return {**super().to_payload(), "theta": self.theta.tolist(),
                "log_scales": dict(self.log_scales), "sources": dict(self.sources), "effect": self.effect}

    @classmethod
    def from_payload(cls, payload: dict) -> "SettingLawModel":
        base = PhysicsDriverModel.from_payload(payload)
        return cls(base.vehicle_class, base.step_length, payload["theta"], payload["log_scales"], payload["sources"],
                   base.residual_std, base.features, payload.get("effect", "distance"))  # older files: distance


@dataclass
class SettingLaws:
    """Everything :func:`setting_laws` computed: the models and what metrics.json records."""

    models: dict[str, SettingLawModel]
    record: dict = field(default_factory=dict)


def _test_files(vd: VehicleData) -> dict[str, str]:
    """stem → the setting of the car's test file (its label only, for the record; never its rows)."""
    return {t.scenario: group_of(t) for t in sorted(vd.test.values(), key=lambda t: t.scenario)}


def transfer_table(vehicles: Mapping[str, VehicleData], fits: Mapping[str, CarFit], dt: float, reference: str,
                   *, lag: bool = True, effect: str = "distance") -> dict[str, dict]:
    """car+setting → {"fleet": pooled window scores, "reference": ...}: each setting a car drove beside the
    reference held out in turn (all its files of it), the car refitted on the rest (training files only)."""
    out = {}
    for car in sorted(vehicles):
        trajs = vehicles[car].train_trajectories()
        for s in sorted(set(fits[car].own()) - {reference}, key=rank):
            rest = [t for t in trajs if group_of(t) != s]
            held = [t for t in trajs if group_of(t) == s]
            if not any(group_of(t) == reference for t in rest):
                continue
            others = {c: f for c, f in fits.items() if c != car}
            fleet = fleet_scales(others, reference)
            if s not in fleet:
                continue
            fit = fit_car(rest, dt, fits[car].theta, reference, lag=lag, fleet=fleet, effect=effect)
            row = {}
            for name, log in (("fleet", fleet[s]), ("reference", 0.0)):
                vc = vehicle_class(car, scaled_theta(fit.theta, log, effect), lag)
                row[name] = score(vc, held, dt, WINDOW).as_dict()
            row["fleet_log_scale"], row["own_log_scale"] = fleet[s], fits[car].log_scales[s]
            row["fold_theta"], row["fold_log_scales"] = fit.theta.tolist(), dict(fit.log_scales)  # the refit on the rest
            out[f"{car}/{s}"] = row
    return out


def prefer(table: Mapping[str, dict], candidate: str, baseline: str, gap_tolerance: float = 0.10) -> bool:
    """Whether, over the held-out-setting folds ``table`` (fold → {name: window scores}), ``candidate`` has a
    lower median window speed RMSE than ``baseline``, a median gap RMSE within ``gap_tolerance`` of it, and
    no more crashed rollouts (no folds: True, the candidate is the default)."""
    if not table:
        return True
    med = {k: {q: statistics.median(r[k][q] for r in table.values()) for q in ("speed_rmse", "gap_rmse")}
           for k in (candidate, baseline)}
    crashes = {k: sum(r[k]["crashes"] for r in table.values()) for k in (candidate, baseline)}
    return (med[candidate]["speed_rmse"] < med[baseline]["speed_rmse"]
            and med[candidate]["gap_rmse"] <= (1 + gap_tolerance) * med[baseline]["gap_rmse"]
            and crashes[candidate] <= crashes[baseline])


def choose_transfer(table: Mapping[str, dict], gap_tolerance: float = 0.10) -> bool:
    """Use the fleet's λ̄ for unseen settings iff it beats the reference law on the held-out-setting folds
    (:func:`prefer`; no folds: True, the module's default)."""
    return prefer(table, "fleet", "reference", gap_tolerance)


def setting_laws(vehicles: Mapping[str, VehicleData], laws: Mapping[str, PhysicsDriverModel], dt: float,
                 *, lag: bool = True, effect: str = "distance") -> SettingLaws | None:
    """``calibrated_setting`` for every car (module docstring); None when no training segment has a known setting.

    ``effect``: what a setting's λ scales (:data:`sim.recorded.calibration.SETTING_EFFECTS`); the whole
    desired distance is what the training folds of ``studies.setting_effect`` chose on exp3_openacc."""
    reference = reference_setting(vehicles)
    if reference is None:
        return None
    trajs = {c: vd.train_trajectories() for c, vd in vehicles.items()}
    first = {c: fit_car(trajs[c], dt, params_of(laws[c].vehicle_class), reference, lag=lag, effect=effect)
             for c in sorted(vehicles) if any(group_of(t) == reference for t in trajs[c])}
    fleet0 = fleet_scales(first, reference)
    fits = dict(first)
    for c in sorted(set(vehicles) - set(first)):  # cars without the reference: their lowest setting at the fleet's
        fits[c] = fit_car(trajs[c], dt, params_of(laws[c].vehicle_class), reference, lag=lag, fleet=fleet0, effect=effect)
    fleet = fleet_scales(fits, reference)
    table = transfer_table(vehicles, fits, dt, reference, lag=lag, effect=effect)
    use_fleet = choose_transfer(table)
    omegas = omega_table(vehicles, fits, dt, reference, use_fleet, lag=lag, effect=effect)
    omega = choose_omega(omegas) if omegas else 0.0
    prior = fleet_theta(fits)
    personal = {c: personalized(fits[c], prior, fleet, omega, trajs[c], dt, reference, lag=lag, effect=effect)
               for c in sorted(vehicles)}
    models, cars = {}, {}
    for c in sorted(vehicles):
        own = _own(personal[c], reference, c in first)
        settings = sorted({s for s in SETTINGS} | set(own), key=rank)
        logs, sources = {}, {}
        for s in settings:
            logs[s], sources[s] = resolve(s, own, fleet, use_fleet)
        sources["unknown"] = "fallback"
        m = SettingLawModel(laws[c].vehicle_class, dt, personal[c].theta, logs, sources, features=laws[c].features,
                            effect=effect)
        m.residual_std = float(np.std(one_step_residual(m, trajs[c])))  # each file under its own setting's law
        models[c] = m
        train_settings = sorted({group_of(t) for t in trajs[c]})
        cars[c] = {"theta": personal[c].theta.tolist(), "log_scales": personal[c].log_scales, "steps": fits[c].steps,
                   "sent": {"theta": fits[c].theta.tolist(), "log_scales": fits[c].log_scales},
                   "law": {s: {"log_scale": logs[s], "source": sources[s]} for s in settings},
                   "train_settings": train_settings,
                   "test_files": _test_files(vehicles[c])}
    record = {"reference": reference, "fleet_log_scales": fleet, "use_fleet_for_unseen": use_fleet,
              "transfer_folds": table, "cars": cars, "prior": dict(zip(PARAMS, prior.tolist())), "omega": omega,
              "omegas": list(OMEGAS), "omega_folds": {c: {f"{w:g}": v for w, v in t.items()} for c, t in omegas.items()},
              "model": f"{LAW_FORMS[effect]}; theta and own lambda pulled toward the fleet's (omega), "
                       "lambda own where driven, fleet FedAvg where not, "
                       "log-linear between neighbours for a setting no car drove, the calibrated law for unknown"}
    return SettingLaws(models, record)
