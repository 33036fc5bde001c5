"""``make train`` of an experiment on recorded data (``[recorded]``): calibrated baseline + learned models.

1. ``calibrated``: per car, Eq. 1-2 fitted on its own training files only
   (:func:`federated.model.kinds.physics_model.calibrate_model`; the variant ``studies.calibration_variants``
   chose by leave-one-training-file-out: actuator lag, whole segments, gap weight 0.1),
   saved as ``models/calibrated/<car>.pt`` (kind ``linear_acc``).
2. The GP methods of ``[model].methods`` with ``[model] prior = "calibrated"``: every car's
   model is a GP on the residual of its own calibrated law
   (:class:`federated.model.kinds.gp_driver.GPDriverModel` with a law prior mean; zero residual mean for ``local``,
   ``pooled``, ``federated``, ``personalized``, the shared linear residual mean for the
   ``_mean`` family). The federation shares only the residual GP's record (log σ_o, log l,
   log σ_ε, + mean_weights); the laws never leave the car. ``pooled`` trains one residual GP
   on every car's residuals (each car's data minus its own law) and adds it to each car's
   law. With ``prior = "none"`` they are the plain GPs of :mod:`federated.pipelines.train`.
3. The residual scale c_r of every (method, car) chosen on training files only
   (:mod:`federated.model.selection.residual_scale`; ``[model] residual_scale``).
4. With ``[model] fleet_law``: ``federated_calibrated`` (FedAvg of the cars' law parameters)
   and ``personalized_calibrated`` (each car refitted toward it, ω chosen on training files;
   :mod:`federated.model.kinds.fleet_law`), kind ``linear_acc``.
4b. With ``[model] setting_law``: ``calibrated_setting``, each car's law with its desired distance
   scaled per ACC headway setting, the fleet's FedAvg scale for a setting the car never drove
   (:mod:`federated.model.kinds.setting_law`), kind ``linear_acc_setting``; each test file scored by
   the law of its setting, its rollouts and its one-step predictive alike.
   Beside it ``personalized_setting``: each car's ``personalized`` GP (record and c_r as trained)
   conditioned on the residuals of its law per setting and rolled out with the law of each
   segment's setting (:mod:`federated.model.kinds.setting_gp`), kind ``gp_physics_setting``.
5. Scores (:mod:`federated.model.evaluation.recorded_scoring`): metrics.json ``rmse`` = the 60 s window
   speed RMSE (the headline), ``recorded`` = every score, ``calibrated`` = each car's law,
   ``uncertainty`` = the predictive scores per test file (:func:`federated.model.evaluation.uncertainty.score_recorded`),
   beside them ``one_step_recalibrated`` and ``recalibration`` (:mod:`federated.model.selection.recalibration`,
   fitted on training files only), ``calibration_bounds`` = every law fit's parameters left on a bound of its
   box and the speeds of each car's training data (:func:`bounds_record`).
6. With ``[federated] privacy_sweep``: :mod:`federated.pipelines.privacy_sweep` on these cars'
   federation (:func:`physics_clients`), every private model's c_r chosen again from it and the
   car's own training files (:func:`private_scores`), metrics.json ``privacy``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sim.recorded.calibration import LOG_SCALE_BOUND, LOWER, PARAMS, UPPER, WINDOW, at_bounds, bound_side, fitted, params_of
from sim.stability import class_stability

from federated.config import TrainSetup
from federated.data import ExperimentData
from federated.federation.builders import calibrate_vehicle, client_settings, physics_template, vehicle_arrays
from federated.federation.client import VehicleClient
from federated.model.gp.gaussian_process import GPSpec
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.kinds.physics_mean import LawMean
from federated.model.kinds.physics_model import PhysicsDriverModel
from federated.model.evaluation.recorded_scoring import score_files, window_scores
from federated.model.kinds import fleet_law, setting_gp, setting_law
from federated.model.selection import recalibration, residual_scale, setting_frame
from federated.model.evaluation.uncertainty import score_recorded
from federated.pipelines.methods import Pool, TrainOutcome, train_methods
from federated.pipelines.privacy_sweep import privacy_record
from federated.records import rounded
from federated.report import recorded_figures, setting_figures, uncertainty_figures


@dataclass
class RecordedOutcome(TrainOutcome):
    """Everything ``make train`` of a recorded experiment computed, before anything is written.

    ``models`` {method: {car: model}} (``calibrated`` first); ``global_params``, ``histories``,
    ``num_examples`` as :class:`~federated.pipelines.methods.TrainOutcome`; ``rmse`` the headline;
    ``record`` the metrics.json keys added for recorded data; ``prior_settings`` its
    ``settings.prior``; ``figures`` {file name: PNG bytes}; ``privacy`` metrics.json's
    ``"privacy"``; ``build`` the federation builder of :func:`physics_clients` the GP methods
    trained with (the privacy sweep retrains from the same one).
    """

    rmse: dict = field(default_factory=dict)
    record: dict = field(default_factory=dict)
    prior_settings: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    privacy: dict | None = None
    build: Callable | None = None


def calibrate_cars(setup: TrainSetup, data: ExperimentData) -> dict[str, PhysicsDriverModel]:
    """car → its calibrated law, fitted on its training trajectories only (what each Flower node fits)."""
    return {car: calibrate_vehicle(setup, car, vd, data.step_length) for car, vd in data.vehicles.items()}


def train_physics(setup: TrainSetup, data: ExperimentData, laws: dict[str, PhysicsDriverModel | None]) -> RecordedOutcome:
    """The GP methods on the residual of each car's law (a law None: the plain GP; see the module docstring):
    the one train loop of :mod:`federated.pipelines.methods` over the cars' physics-mean GPs."""
    arrays = {v: vehicle_arrays(setup.features, vd) for v, vd in data.vehicles.items()}
    out = RecordedOutcome(num_examples={v: int(len(t)) for v, (_, t) in arrays.items()})
    out.build = physics_clients(setup, arrays, laws, data.step_length)
    return train_methods(setup, out.build, residual_pool(setup, data.step_length), out)


def residual_pool(setup: TrainSetup, dt: float) -> Pool:
    """The pooled baseline of recorded cars: one residual GP on every car's data minus its own law,
    added to each car's law."""
    settings = client_settings(setup.fed)

    def pool(mean: str, clients: list[VehicleClient]) -> dict:
        z = np.concatenate([c.z for c in clients])
        r = np.concatenate([c.t - c.model.law_mean(c.z) for c in clients])
        blank = GPDriverModel(GPSpec(setup.features.dim, mean, setup.model.cond_cap), setup.features,
                              law_prior=LawMean(setup.features, None, dt))
        pooled = VehicleClient("pooled", blank, z, r, settings).train_local(setup.fed.rounds)
        return {c.vehicle: pooled.with_law(c.model.law) for c in clients}
    return pool


def physics_clients(setup: TrainSetup, arrays: dict, laws: dict[str, PhysicsDriverModel | None], dt: float):
    """mean → (template, clients): every car's physics-mean GP on the residual of its own law (None: a plain GP).

    The federation of one GP mean family, as :mod:`federated.pipelines.privacy_sweep` takes it
    (``build``); the template is the first car's (the shared record is the same for every car)."""
    settings = client_settings(setup.fed)

    def build(mean: str):
        clients = [VehicleClient(v, physics_template(setup, mean, laws[v], dt), z, t, settings)
                   for v, (z, t) in arrays.items()]
        return clients[0].model, clients
    return build


def choose_scales(setup: TrainSetup, data: ExperimentData, models: dict) -> tuple[dict, dict]:
    """Set c_r on every physics-mean model; returns ({method: {car: c_r}}, {method: {car: {c_r: fold scores}}})."""
    prior = setup.prior
    chosen, tables = {}, {}
    gp_methods = [method for method, per_car in models.items() if all(m.kind == "gp_physics" for m in per_car.values())]
    by_car: dict[str, dict] = {}  # car → method → its fold table, every method of a car rolled out together
    if isinstance(prior.residual_scale, str):
        for car in dict.fromkeys(car for method in gp_methods for car in models[method]):
            members = {method: models[method][car] for method in gp_methods if car in models[method]}
            by_car[car] = residual_scale.scale_tables(members, data.vehicles[car], data.step_length,
                                                      prior.residual_scales)
    for method in gp_methods:
        per_car = models[method]
        if isinstance(prior.residual_scale, str):
            tab = {car: by_car[car][method] for car in per_car}
            tables[method] = {car: {f"{c:g}": s for c, s in t.items()} for car, t in tab.items()}
            scales = residual_scale.choose(tab, prior.residual_scale)
        else:
            scales = {car: float(prior.residual_scale) for car in per_car}
        models[method] = {car: m.with_law(m.law, scales[car]) for car, m in per_car.items()}
        chosen[method] = scales
    return chosen, tables


def evaluate_recorded(models: dict, data: ExperimentData) -> tuple[dict, dict, dict]:
    """(rmse {method: {car: {stem: m/s}}} = 60 s window speed RMSE, recorded scores, whole-segment rollouts)."""
    rmse, recorded, traces = {}, {}, {}
    for method, per_car in models.items():
        for car, model in per_car.items():
            for stem, (entry, whole) in score_files(model, data.vehicles[car].segments("test"), data.step_length).items():
                rmse.setdefault(method, {}).setdefault(car, {})[stem] = entry["speed_rmse_windows"]
                recorded.setdefault(method, {}).setdefault(car, {})[stem] = entry
                traces.setdefault(method, {}).setdefault(car, {})[stem] = whole
    return rmse, recorded, traces


PRIVATE_POST_PROCESSING = (
    "recorded cars: each car's private model is its own calibrated law (fitted on its own training files) plus the "
    "residual GP with the private theta_hat (federated) or personalized from it on its own data (personalized), "
    "conditioned on its own data; its residual scale c_r is re-chosen for every private model from that model and "
    "the car's own training files (model.residual_scale per_car or a fixed number), so nothing else depends on "
    "another car's data")


def private_scores(setup: TrainSetup, data: ExperimentData):
    """The sweep's ``score`` (:mod:`federated.pipelines.privacy_sweep`): c_r chosen again for each private model
    (:func:`choose_scales`, the car's own training files), then the 60 s window speed RMSE of every test file.

    Returns ``(rmse {method: {car: {stem: m/s}}}, {method: {car: c_r}})`` (``prior = "none"``: rmse alone)."""
    use = setup.prior.prior == "calibrated"

    def score(models: dict):
        models = {method: dict(per_car) for method, per_car in models.items()}
        scales = choose_scales(setup, data, models)[0] if use else None
        rmse = {method: {car: {stem: s["speed_rmse"] for stem, s in
                               window_scores(model, data.vehicles[car].segments("test"), data.step_length).items()}
                         for car, model in per_car.items() if data.vehicles[car].test}  # as evaluate_recorded
                for method, per_car in models.items()}
        return rmse if scales is None else (rmse, scales)
    return score


def calibrated_record(laws: dict[str, PhysicsDriverModel]) -> dict:
    """car → the calibrated law's parameters, residual_std (m/s²) and analytic string stability."""
    out = {}
    for car, m in laws.items():
        vc = m.vehicle_class
        stab = class_stability(vc)
        out[car] = {"K": list(vc.K), "tau": vc.tau, "delta": vc.delta, "actuator_lag": vc.actuator_lag,
                    "a_min": vc.a_min, "a_max": vc.a_max, "residual_std": m.residual_std,
                    "peak_gain": stab.peak_gain, "string_stable": bool(stab.string_stable)}
    return out


def bounds_record(laws: dict[str, dict], setting: dict | None, data: ExperimentData, lag: bool) -> dict:
    """metrics.json ``calibration_bounds``: where a law fit stopped at the edge of its box, and what the data fix.

    ``laws`` {method: {car: model}} of the methods whose law is fitted per car (``calibrated``, and
    ``personalized_calibrated`` with ``fleet_law``); ``setting`` metrics.json's ``setting_law`` (its cars' θ and
    log λ, ``calibrated_setting``), or None. Returns {"bounds": {parameter: [lower, upper]} of the fitted
    parameters, "log_scale_bound": ±log λ of the setting scales, "at_bounds": {method: {car: {parameter:
    "lower" | "upper"}}} (``log_scale.<setting>`` for a setting scale), "training_speeds": {car: {"mean",
    "std", "p05", "p95" (m/s, every sample of its training files), "desired_gap" (m, τ*·v̄ + δ* of its
    ``calibrated`` law at the mean speed v̄: what a fit at about one speed fixes, while τ* and δ* apart it
    does not)}}}."""
    out = {method: {car: at_bounds(params_of(m.vehicle_class), lag) for car, m in per_car.items()}
           for method, per_car in laws.items()}
    if setting:
        out[setting_law.METHOD] = {car: {**at_bounds(c["theta"], lag),
                                         **{f"log_scale.{g}": side for g, v in c["log_scales"].items()
                                            if (side := bound_side(v, -LOG_SCALE_BOUND, LOG_SCALE_BOUND))}}
                                   for car, c in setting["cars"].items()}
    speeds = {}
    for car, vd in data.vehicles.items():
        v = np.concatenate([t.speed for t in vd.train_trajectories()])
        vc = laws["calibrated"][car].vehicle_class
        speeds[car] = {"mean": float(v.mean()), "std": float(v.std()), "p05": float(np.percentile(v, 5)),
                       "p95": float(np.percentile(v, 95)), "desired_gap": vc.tau * float(v.mean()) + vc.delta}
    return {"bounds": {PARAMS[i]: [float(LOWER[i]), float(UPPER[i])] for i in fitted(lag)},
            "log_scale_bound": LOG_SCALE_BOUND, "at_bounds": out, "training_speeds": speeds}


def train_fleet_law(setup: TrainSetup, data: ExperimentData, laws: dict, outcome: RecordedOutcome) -> dict:
    """{federated_calibrated, personalized_calibrated: {car: law}} (``fleet_law`` on; else {}); records ω's choice."""
    if not setup.prior.fleet_law:
        return {}
    lag, seed = setup.prior.calibration_lag, setup.experiment.seed
    table = fleet_law.omega_table(data.vehicles, laws, data.step_length, lag=lag, seed=seed)
    omega = fleet_law.choose_omega(table)
    prior, fed, pers = fleet_law.fleet_laws(data.vehicles, laws, data.step_length, omega, lag=lag, seed=seed)
    outcome.record["fleet_law"] = {"prior": dict(zip(fleet_law.PARAMS, prior.tolist())), "omega": omega,
                                   "omegas": list(fleet_law.OMEGAS),
                                   "omega_folds": {c: {f"{w:g}": s for w, s in t.items()} for c, t in table.items()}}
    return {"federated_calibrated": fed, "personalized_calibrated": pers}


def train_setting_law(setup: TrainSetup, data: ExperimentData, laws: dict, outcome: RecordedOutcome) -> dict:
    """{calibrated_setting: {car: law per headway setting}} (``setting_law`` on and some training setting known;
    else {}); records the fits, the fleet's scales and the held-out-setting folds (:mod:`federated.model.kinds.setting_law`)."""
    if not setup.prior.setting_law:
        return {}
    got = setting_law.setting_laws(data.vehicles, laws, data.step_length, lag=setup.prior.calibration_lag)
    if got is None:
        return {}
    outcome.record["setting_law"] = got.record
    return {setting_law.METHOD: got.models}


def add_setting_gp(data: ExperimentData, outcome: RecordedOutcome) -> None:
    """``personalized_setting`` (:mod:`federated.model.kinds.setting_gp`) beside ``calibrated_setting``, when
    both it and ``personalized`` on the calibrated prior were trained (c_r already chosen); whether its GP
    reads the gap in the setting's frame is chosen on the held-out-setting folds
    (:mod:`federated.model.selection.setting_frame`), recorded as metrics.json ``setting_gp``."""
    models = outcome.models
    gps, laws = models.get(setting_gp.BASE), models.get(setting_law.METHOD)
    if not gps or not laws or not all(m.kind == "gp_physics" for m in gps.values()):
        return
    table = setting_frame.frame_table(gps, laws, data.vehicles, outcome.record["setting_law"]["transfer_folds"],
                                      data.step_length)
    frame = setting_frame.choose_frame(table)
    models[setting_gp.METHOD] = setting_gp.setting_gps(gps, laws, data.vehicles, frame)
    outcome.record["setting_gp"] = {"base": setting_gp.BASE, "frame": frame, "frame_folds": table}


def add_recalibrated(models: dict, data: ExperimentData, uncertainty: dict) -> dict:
    """Recalibrated one-step scores beside the raw ones (``one_step_recalibrated`` in each ``uncertainty`` record).

    The rule and its (s, ν) per (method, car) come from the car's training files only
    (:mod:`federated.model.selection.recalibration`); returns metrics.json ``recalibration``
    {method: {car: {"rule", "scale", "nu", "points", "folds", "folds_scores"}}}.
    """
    fitted, record = recalibration.fit_models(models, data)
    for method, per_car in recalibration.score_files(models, data, fitted).items():
        for car, per_file in per_car.items():
            for stem, entry in per_file.items():
                uncertainty[method][car][stem]["one_step_recalibrated"] = entry
    return record


def train_recorded(setup: TrainSetup, data: ExperimentData) -> RecordedOutcome:
    """Calibrate, train, choose c_r, score and draw one recorded experiment (nothing written)."""
    laws = calibrate_cars(setup, data)
    use = setup.prior.prior == "calibrated"
    outcome = train_physics(setup, data, {car: laws[car] if use else None for car in laws})
    outcome.models = {"calibrated": laws, **train_fleet_law(setup, data, laws, outcome),
                      **train_setting_law(setup, data, laws, outcome), **outcome.models}
    scales, tables = choose_scales(setup, data, outcome.models) if use else ({}, {})
    for per_car in outcome.models.values():  # [model] residual_variance: the GP methods' predictive variance
        for m in per_car.values():
            if m.kind == "gp_physics":
                m.residual_variance = setup.prior.residual_variance
    add_setting_gp(data, outcome)
    outcome.rmse, recorded, traces = evaluate_recorded(outcome.models, data)
    outcome.prior_settings = rounded({**setup.prior.record(), "window": WINDOW,
                                      "rmse": "60 s window speed RMSE (m/s), the headline of recorded experiments"})
    uncertainty, bands = score_recorded(outcome.models, data, setup.fed.seed)  # NLPD, coverage, 60 s rollout bands
    recal = add_recalibrated(outcome.models, data, uncertainty)
    fits = {m: outcome.models[m] for m in ("calibrated", "personalized_calibrated") if m in outcome.models}
    bounds = bounds_record(fits, outcome.record.get("setting_law"), data, setup.prior.calibration_lag)
    outcome.record = rounded({"recorded": recorded, "calibrated": calibrated_record(laws),
                              "residual_scale": scales, "residual_scale_folds": tables, "uncertainty": uncertainty,
                              "recalibration": recal, "calibration_bounds": bounds,
                              **outcome.record})
    score = private_scores(setup, data) if data.has_test else None  # test = []: no sweep to score
    outcome.privacy = privacy_record(setup, len(data.vehicles), outcome.build, score,
                                     post_processing=PRIVATE_POST_PROCESSING)
    outcome.figures = recorded_figures.render_all(data, traces)
    outcome.figures.update(setting_figures.render_all(data.experiment, outcome.record, traces, data.step_length))
    outcome.figures.update(uncertainty_figures.render_all(data, outcome.record["uncertainty"], bands, True))
    return outcome
