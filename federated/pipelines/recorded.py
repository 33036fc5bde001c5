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

from dataclasses import dataclass, field

import numpy as np

from sim.recorded.calibration import LOG_SCALE_BOUND, LOWER, PARAMS, UPPER, WINDOW, at_bounds, bound_side, fitted, params_of
from sim.stability import class_stability

from federated import registry
from federated.config import TrainSetup, ordered_methods
from federated.data import ExperimentData
from federated.federation.builders import calibrate_vehicle
from federated.model.evaluation.recorded_scoring import score_files, window_scores
from federated.model.evaluation.uncertainty import score_recorded
from federated.model.families.gp import choose_scales
from federated.model.families.setting import SettingLawFamily
from federated.model.kinds.setting_law import METHOD as SETTING_METHOD
from federated.model.selection import recalibration
from federated.pipelines.methods import TrainOutcome, Trainer
from federated.pipelines.privacy_sweep import privacy_record
from federated.records import rounded
from federated.report import recorded_figures, setting_figures, uncertainty_figures
from federated.report.roles import ReportMethods


@dataclass
class RecordedOutcome(TrainOutcome):
    """Everything ``make train`` of a recorded experiment computed, before anything is written.

    ``models`` {method: {car: model}} (``calibrated`` first); ``global_params``, ``histories``,
    ``num_examples``, ``records`` as :class:`~federated.pipelines.methods.TrainOutcome`; ``rmse`` the headline;
    ``record`` the metrics.json keys added for recorded data; ``prior_settings`` its
    ``settings.prior``; ``figures`` {file name: PNG bytes}; ``privacy`` metrics.json's
    ``"privacy"``; ``trainer`` the :class:`~federated.pipelines.methods.Trainer` the methods trained with
    (the privacy sweep retrains from its clients).
    """

    rmse: dict = field(default_factory=dict)
    record: dict = field(default_factory=dict)
    prior_settings: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    privacy: dict | None = None
    trainer: Trainer | None = None


def calibrate_cars(setup: TrainSetup, data: ExperimentData) -> dict:
    """car → its calibrated law, fitted on its training trajectories only (what each Flower node fits)."""
    return {car: calibrate_vehicle(setup, car, vd, data.step_length) for car, vd in data.vehicles.items()}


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


SETTING_RECORD = SettingLawFamily.record_key  # metrics.json key of the law per headway setting

PRIVATE_POST_PROCESSING = (
    "recorded cars: each car's private model is its own calibrated law (fitted on its own training files) plus the "
    "residual GP with the private theta_hat (federated) or personalized from it on its own data (personalized), "
    "conditioned on its own data; its residual scale c_r is re-chosen for every private model from that model and "
    "the car's own training files (model.residual_scale per_car or a fixed number), so nothing else depends on "
    "another car's data")


def private_scores(setup: TrainSetup, data: ExperimentData):
    """The sweep's ``score`` (:mod:`federated.pipelines.privacy_sweep`): c_r chosen again for each private model
    (:func:`federated.model.families.gp.choose_scales`, the car's own training files), then the 60 s window speed
    RMSE of every test file.

    Returns ``(rmse {method: {car: {stem: m/s}}}, {method: {car: c_r}})`` (``prior = "none"``: rmse alone)."""
    use = setup.calibrated_prior

    def score(models: dict):
        models = {method: dict(per_car) for method, per_car in models.items()}
        scales = choose_scales(models, data, setup.prior)[0] if use else None
        rmse = {method: {car: {stem: s["speed_rmse"] for stem, s in
                               window_scores(model, data.vehicles[car].segments("test"), data.step_length).items()}
                         for car, model in per_car.items() if data.vehicles[car].test}  # as evaluate_recorded
                for method, per_car in models.items()}
        return rmse if scales is None else (rmse, scales)
    return score


def calibrated_record(laws: dict) -> dict:
    """car → the calibrated law's parameters, residual_std (m/s²) and analytic string stability."""
    out = {}
    for car, m in laws.items():
        vc = m.vehicle_class
        stab = class_stability(vc)
        out[car] = {"K": list(vc.K), "tau": vc.tau, "delta": vc.delta, "actuator_lag": vc.actuator_lag,
                    "a_min": vc.a_min, "a_max": vc.a_max, "residual_std": m.residual_std,
                    "peak_gain": stab.peak_gain, "string_stable": bool(stab.string_stable)}
    return out


def bounds_record(laws: dict[str, dict], calibrated: dict, setting: dict | None, data: ExperimentData,
                  lag: bool) -> dict:
    """metrics.json ``calibration_bounds``: where a law fit stopped at the edge of its box, and what the data fix.

    ``laws`` {method: {car: model}} of the methods whose law is fitted per car (the prior method's family
    trained locally or personalized: ``calibrated``, and ``personalized_calibrated`` with ``fleet_law``);
    ``calibrated`` {car: its calibrated law}; ``setting`` metrics.json's ``setting_law`` (its cars' θ and
    log λ, ``calibrated_setting``), or None. Returns {"bounds": {parameter: [lower, upper]} of the fitted
    parameters, "log_scale_bound": ±log λ of the setting scales, "at_bounds": {method: {car: {parameter:
    "lower" | "upper"}}} (``log_scale.<setting>`` for a setting scale), "training_speeds": {car: {"mean",
    "std", "p05", "p95" (m/s, every sample of its training files), "desired_gap" (m, τ*·v̄ + δ* of its
    ``calibrated`` law at the mean speed v̄: what a fit at about one speed fixes, while τ* and δ* apart it
    does not)}}}."""
    out = {method: {car: at_bounds(params_of(m.vehicle_class), lag) for car, m in per_car.items()}
           for method, per_car in laws.items()}
    if setting:
        out[SETTING_METHOD] = {car: {**at_bounds(c["theta"], lag),
                                         **{f"log_scale.{g}": side for g, v in c["log_scales"].items()
                                            if (side := bound_side(v, -LOG_SCALE_BOUND, LOG_SCALE_BOUND))}}
                                   for car, c in setting["cars"].items()}
    speeds = {}
    for car, vd in data.vehicles.items():
        v = np.concatenate([t.speed for t in vd.train_trajectories()])
        vc = calibrated[car].vehicle_class
        speeds[car] = {"mean": float(v.mean()), "std": float(v.std()), "p05": float(np.percentile(v, 5)),
                       "p95": float(np.percentile(v, 95)), "desired_gap": vc.tau * float(v.mean()) + vc.delta}
    return {"bounds": {PARAMS[i]: [float(LOWER[i]), float(UPPER[i])] for i in fitted(lag)},
            "log_scale_bound": LOG_SCALE_BOUND, "at_bounds": out, "training_speeds": speeds}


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
    trainer = Trainer(setup, data, laws)
    outcome = RecordedOutcome(num_examples={v: int(len(t)) for v, (_, t) in trainer.arrays.items()}, trainer=trainer)
    trainer.run(outcome)
    outcome.models = {m: outcome.models[m] for m in ordered_methods(outcome.models)}
    outcome.record.update(outcome.records)
    outcome.rmse, recorded, traces = evaluate_recorded(outcome.models, data)
    outcome.prior_settings = rounded({**setup.prior.record(), "window": WINDOW,
                                      "rmse": "60 s window speed RMSE (m/s), the headline of recorded experiments"})
    uncertainty, bands = score_recorded(outcome.models, data, setup.fed.seed)  # NLPD, coverage, 60 s rollout bands
    recal = add_recalibrated(outcome.models, data, uncertainty)
    fits = {m: outcome.models[m] for m in outcome.models if setup.method(m).family == setup.method(setup.prior_method).family
            and (setup.method(m).sharing == registry.LOCAL or setup.method(m).personalization != registry.NONE)}
    bounds = bounds_record(fits, laws, outcome.record.get(SETTING_RECORD), data, setup.prior.calibration_lag)
    outcome.record = rounded({"recorded": recorded, "calibrated": calibrated_record(laws),
                              "uncertainty": uncertainty, "recalibration": recal, "calibration_bounds": bounds,
                              **outcome.record})
    score = private_scores(setup, data) if data.has_test else None  # test = []: no sweep to score
    outcome.privacy = privacy_record(setup, len(data.vehicles), trainer, score,
                                     post_processing=PRIVATE_POST_PROCESSING)
    table = ReportMethods.of_setup(setup)
    outcome.figures = recorded_figures.render_all(data, traces, table)
    outcome.figures.update(setting_figures.render_all(data.experiment, outcome.record, traces, data.step_length, table))
    outcome.figures.update(uncertainty_figures.render_all(data, outcome.record["uncertainty"], bands, True, table))
    return outcome
