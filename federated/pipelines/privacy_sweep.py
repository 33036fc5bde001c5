"""What privacy costs: ``[federated] privacy_sweep`` retrains the federated methods under DP.

For each federation a swept method reads (its family, strategy and options):

1. the clip norm C: the configured number, or ``"median"``, the median of ‖θ_v − θ̂‖₂ over
   every (vehicle, round) of a non-private in-process run (the same θ̂ as the method's
   ordinary run). A training-side quantity, never a test score; choosing it from the
   private data is itself not private (a deployment fixes C in advance, e.g. from a pilot
   fleet or by private quantile estimation), which the report states;
2. for every noise multiplier z and repeat k: Algorithm 1 with
   :class:`federated.federation.privacy.DPFedAvg` (noise seed = federation seed + k) on the
   configured runner, then personalization (Eq. 8) on each vehicle from the private θ̂;
3. test RMSE of every swept method (mean, std and each repeat) and ε at δ
   (:mod:`federated.federation.accountant`) for the S rounds.

The experiment decides two things, passed in (:func:`run_sweep`): the
:class:`~federated.pipelines.methods.Trainer` its methods trained with (the clients of every
method's family: a simulated experiment's GPs, a recorded one's physics-mean GPs on each car's
law), and ``score(models)``,
the test RMSE ``{method: {vehicle: {scenario: m/s}}}`` of per-vehicle models (:func:`test_rmse`:
the offline speed RMSE). Whatever ``score`` fits on a model must use only that vehicle's own
data and the model (post-processing of the private θ̂), or the sweep is not DP end to end.
``score`` may return ``(rmse, extra)``: ``extra`` ``{method: {vehicle: value}}`` (e.g. a
recorded car's re-chosen residual scale) is kept per level and repeat as ``"chosen"``.

Returns the ``"sweep"`` part of metrics.json's ``"privacy"`` record.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from federated.config import DPConfig, TrainSetup
from federated.data import ExperimentData
from federated.federation import accountant
from federated.federation.inprocess import run_inprocess
from federated.federation.builders import make_strategy
from federated.federation.privacy import NormRecorder
from federated.federation.runners import run_federation
from federated.model.evaluation.scoring import predicted_speed, rmse
from federated import registry
from federated.pipelines.methods import Trainer, method_models


#: {method: {vehicle: model}} → {method: {vehicle: {scenario: RMSE m/s}}}, or that and an extra record
Score = Callable[[dict], "dict | tuple[dict, dict]"]


def _scores(models: dict, data: ExperimentData) -> dict:
    """{vehicle: {scenario: RMSE m/s}} of one method's per-vehicle models."""
    return {v: {s: rmse(predicted_speed(m, traj), traj.speed) for s, traj in sorted(data.vehicles[v].test.items())}
            for v, m in models.items()}


def test_rmse(data: ExperimentData) -> Score:
    """The score of a simulated experiment: offline speed RMSE on every test scenario."""
    return lambda models: {method: _scores(per_vehicle, data) for method, per_vehicle in models.items()}


def _scored(score: Score, models: dict) -> tuple[dict, dict | None]:
    got = score(models)
    return got if isinstance(got, tuple) else (got, None)


def _over_repeats(runs: list[dict]) -> tuple[dict, dict, dict]:
    """Mean, std and the list over repeats of {vehicle: {scenario: RMSE}}."""
    mean: dict = {}
    std: dict = {}
    each: dict = {}
    for v in runs[0]:
        for s in runs[0][v]:
            values = np.array([r[v][s] for r in runs])
            mean.setdefault(v, {})[s] = float(values.mean())
            std.setdefault(v, {})[s] = float(values.std())
            each.setdefault(v, {})[s] = values.tolist()
    return mean, std, each


def calibration_norms(clients, template, setup: TrainSetup, spec=None) -> tuple[list[float], object]:
    """‖θ_v − θ̂‖₂ of every (vehicle, round) of a non-private in-process run of ``spec``'s strategy, and its result."""
    fed = setup.fed
    inner = make_strategy(template, replace(fed, dp=None), spec=spec)
    recorder = NormRecorder(template.get_shared(), template.param_bounds(), min_replies=fed.min_replies, inner=inner)
    result = run_inprocess(clients, template.get_shared(), recorder, clients[0].family.rounds(fed.rounds),
                           progress=False)
    return recorder.norms, result


def federations(setup: TrainSetup, methods) -> list[tuple[registry.MethodSpec, list[str]]]:
    """The swept methods grouped by the federation they read: (its unpersonalized method's spec, the methods)."""
    groups: dict[tuple, list[str]] = {}
    for m in methods:
        groups.setdefault(setup.method(m).federation, []).append(m)
    out = []
    for key, names in groups.items():
        base = next((m for m in names if setup.method(m).personalization == registry.NONE), names[0])
        out.append((setup.method(base), names))
    return out


def run_sweep(setup: TrainSetup, fleet_size: int, trainer: Trainer, score: Score) -> dict | None:
    """The sweep of the module docstring over ``fleet_size`` vehicles. None if not configured."""
    sweep = setup.fed.privacy_sweep
    if sweep is None:
        return None
    fed = setup.fed
    record: dict = {"noise_multipliers": list(sweep.noise_multipliers), "repeats": sweep.repeats, "delta": sweep.delta,
                    "methods": list(sweep.methods), "rounds": fed.rounds, "fleet_size": fleet_size,
                    "clip": {}, "clip_source": {}, "update_norms": {}, "non_private": {}, "levels": []}
    levels = [{"noise_multiplier": z, "epsilon": accountant.epsilon_rdp(z, fed.rounds, sweep.delta),
               "epsilon_exact": accountant.epsilon_exact(z, fed.rounds, sweep.delta),
               "noise_std": {}, "rmse": {}, "rmse_std": {}, "rmse_runs": {}} for z in sweep.noise_multipliers]
    for base, names in federations(setup, sweep.methods):
        key = base.name
        clients = trainer.clients(base)
        template = clients[0].model

        def models_of(result) -> dict:
            return {m: method_models(setup, setup.method(m), clients, result) for m in names}

        norms, plain = calibration_norms(clients, template, setup, base)
        scores, extra = _scored(score, models_of(plain))
        record["non_private"].update(scores)
        if extra is not None:
            record.setdefault("non_private_chosen", {}).update(extra)
        clip = float(np.median(norms)) if sweep.clip == "median" else float(sweep.clip)
        record["clip"][key] = clip
        record["clip_source"][key] = ("median update norm of a non-private run" if sweep.clip == "median"
                                      else "configured")
        record["update_norms"][key] = {q: float(np.quantile(norms, p)) for q, p in
                                       (("p10", 0.1), ("median", 0.5), ("p90", 0.9), ("max", 1.0))}
        for level in levels:
            z = level["noise_multiplier"]
            runs: dict[str, list] = {}
            for k in range(sweep.repeats):
                dp = DPConfig(clip=clip, noise_multiplier=z, delta=sweep.delta, noise_seed=fed.seed + k)
                private = replace(fed, dp=dp)
                personal = [m for m in names if setup.method(m).personalization != registry.NONE]
                result = run_federation(fed.runner, clients, template, private, setup=setup, method=key,
                                        personalize=personal[0] if len(personal) == 1 else None,
                                        desc=f"{setup.experiment.name} {key} z={z:g} #{k}")
                scores, extra = _scored(score, models_of(result))
                for method, per_vehicle in scores.items():
                    runs.setdefault(method, []).append(per_vehicle)
                    if extra is not None:
                        level.setdefault("chosen", {}).setdefault(method, []).append(extra[method])
            for method, method_runs in runs.items():
                level["rmse"][method], level["rmse_std"][method], level["rmse_runs"][method] = _over_repeats(method_runs)
            level["noise_std"][key] = z * clip / fleet_size
    record["levels"] = levels
    return record


GUARANTEE = ("vehicle-level (user-level) (epsilon, delta)-DP of the published global parameters of every round: "
             "adjacent fleets differ by one vehicle's whole dataset (add/remove one vehicle); central DP, the "
             "aggregator is trusted to clip and add the noise; personalization and conditioning stay on the vehicle "
             "(post-processing). The per-round global_loss diagnostic and N_v are not privatized.")
MECHANISM = ("DP-FedAvg with fixed clipping: each update theta_v - theta_hat (flattened log-hyperparameters and "
             "mean weights) clipped to L2 norm C, summed, N(0, (z C)^2) added once, divided by the fleet size n "
             "(uniform weights fixed in advance, not N_v/sum N)")


NOTHING_TO_SCORE = "no test scenarios: nothing to score, no private model trained"


def privacy_record(setup: TrainSetup, fleet_size: int, trainer: Trainer, score: Score | None,
                   post_processing: str | None = None) -> dict | None:
    """metrics.json's ``"privacy"``: the guarantee, the accountant, ε of ``[federated] dp`` and the sweep.

    ``score`` None: the experiment has no test scenarios, and a configured sweep is recorded as
    ``{"skipped": NOTHING_TO_SCORE}`` (its private models would be scored on nothing).
    ``post_processing``: what else the experiment fits on a vehicle from the private θ̂ (kept
    as ``"post_processing"`` when given)."""
    fed = setup.fed
    if fed.dp is None and fed.privacy_sweep is None:
        return None
    record: dict = {"guarantee": GUARANTEE, "mechanism": MECHANISM, "accountant": accountant.ACCOUNTANT}
    if post_processing is not None:
        record["post_processing"] = post_processing
    if fed.dp is not None:
        dp = fed.dp
        record["dp"] = {"clip": dp.clip, "noise_multiplier": dp.noise_multiplier, "delta": dp.delta,
                        "rounds": fed.rounds, "fleet_size": fleet_size,
                        "noise_std": dp.noise_multiplier * dp.clip / fleet_size,
                        "epsilon": accountant.epsilon_rdp(dp.noise_multiplier, fed.rounds, dp.delta),
                        "epsilon_exact": accountant.epsilon_exact(dp.noise_multiplier, fed.rounds, dp.delta)}
    if score is None:
        sweep = None if fed.privacy_sweep is None else {"skipped": NOTHING_TO_SCORE}
    else:
        sweep = run_sweep(setup, fleet_size, trainer, score)
    if sweep is not None:
        record["sweep"] = sweep
    return record
