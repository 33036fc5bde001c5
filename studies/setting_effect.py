"""What a headway setting changes in a car's law (``calibrated_setting``), chosen on training files only.

Candidates: the setting's scale λ_s multiplies the whole desired distance, d*_s = λ_s·(v·τ* + δ*)
("distance", what ``make train`` ships), or the time gap only, d*_s = λ_s·v·τ* + δ* ("time_gap",
:data:`sim.recorded.calibration.SETTING_EFFECTS`); beside them the car's one law for every setting
(``calibrated``, no setting). Two kinds of folds, both over training files (test files are never read):

- **held-out setting** (:func:`federated.model.kinds.setting_law.transfer_table`): each setting a car
  drove beside the reference held out (all its files of it), the car refitted on the rest and the
  held-out files rolled out with the fleet's λ̄_s of the other cars: the transfer case;
- **own setting**, leave one training file out (:func:`federated.model.folds.training_folds`): a
  file whose setting the car drove in another training file held out, the car refitted on the rest (warm start from its fit on all its
  training files) and the file rolled out with the refit's own λ of its setting; ``calibrated``
  refitted on the rest the same way (2 starts, warm start from the car's calibrated law).

Scores are 60 s windows (:data:`sim.recorded.calibration.WINDOW`), median over folds. An effect
is preferred over the shipped one when it is lower on both kinds of folds' median speed RMSE.

``python -m studies.setting_effect CONFIG`` (a trained ``[recorded]`` experiment: the calibrated
laws are read from its models) prints the table and writes ``results/<exp>/setting_effect.json``.
On exp3_openacc it kept "distance" (docs/methods.md has the table).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

from sim.recorded.calibration import SETTING_EFFECTS, WINDOW, calibrate, params_of, scaled_theta, score, vehicle_class

from federated.data import DataError, VehicleData
from federated.model.folds import training_folds
from federated.model.kinds import setting_law
from federated.model.kinds.physics_model import PhysicsDriverModel

from studies.trained import calibrated_laws, fold_medians, report, study_main

ONE_LAW = "calibrated"  # the car's one law for every setting, the baseline of the own-setting folds
SHIPPED = "distance"


def own_setting_folds(vehicles: Mapping[str, VehicleData], laws: Mapping[str, PhysicsDriverModel],
                      fitted: setting_law.SettingLaws | None, dt: float, effect: str | None, *,
                      lag: bool = True) -> dict:
    """fold "car/stem" → window scores of the held-out training file (module docstring); ``effect`` None:
    :data:`ONE_LAW` (``fitted`` None). ``fitted``: the effect's
    :func:`~federated.model.kinds.setting_law.setting_laws` on all training files (the warm starts, the
    reference and the fleet's λ̄)."""
    out = {}
    for car in sorted(vehicles):
        for stem, rest, held in training_folds(vehicles[car]):
            s = held[0].setting
            if s is None or not any(setting_law.group_of(t) == s for t in rest):
                continue  # an unknown setting, or one the car drove in this file only (a held-out-setting fold)
            if effect is None:
                vc = calibrate(rest, dt, name=car, lag=lag, starts=2, init=[params_of(laws[car].vehicle_class)]).vehicle_class
            else:
                fit = setting_law.fit_car(rest, dt, fitted.models[car].theta, fitted.record["reference"], lag=lag,
                                          fleet=fitted.record["fleet_log_scales"], effect=effect)
                vc = vehicle_class(car, scaled_theta(fit.theta, fit.log_scales.get(s, 0.0), effect), lag)
            out[f"{car}/{stem}"] = score(vc, held, dt, WINDOW).as_dict()
    return out


def compare(vehicles: Mapping[str, VehicleData], laws: Mapping[str, PhysicsDriverModel], dt: float,
            effects: Sequence[str] = tuple(SETTING_EFFECTS), *, lag: bool = True) -> dict:
    """Per candidate: its folds of both kinds and their medians, and the effect the folds prefer."""
    candidates: dict = {}
    for effect in effects:
        fitted = setting_law.setting_laws(vehicles, laws, dt, lag=lag, effect=effect)
        if fitted is None:
            raise DataError("no training segment has a known headway setting: nothing to compare")  # exit 2
        transfer = {k: r["fleet"] for k, r in fitted.record["transfer_folds"].items()}
        own = own_setting_folds(vehicles, laws, fitted, dt, effect, lag=lag)
        candidates[effect] = {"held_out_setting": {"folds": transfer, "median": fold_medians(transfer)},
                              "own_setting": {"folds": own, "median": fold_medians(own)},
                              "fleet_log_scales": fitted.record["fleet_log_scales"]}
    one = own_setting_folds(vehicles, laws, None, dt, None, lag=lag)
    candidates[ONE_LAW] = {"own_setting": {"folds": one, "median": fold_medians(one)}}
    return {"window": WINDOW, "candidates": candidates, "preferred": preferred(candidates)}


def preferred(candidates: Mapping[str, dict]) -> str:
    """The shipped effect unless another is lower on the median speed RMSE of both kinds of folds."""
    def med(effect, kind):
        m = candidates[effect][kind]["median"]["speed_rmse"]
        return float("inf") if m is None else m
    for effect in candidates:
        if effect in (SHIPPED, ONE_LAW):
            continue
        if all(med(effect, k) < med(SHIPPED, k) for k in ("held_out_setting", "own_setting")):
            return effect
    return SHIPPED


def format_table(result: Mapping) -> str:
    """The medians per candidate, one line each, and the decision."""
    lines = [f"{'candidate':12s} {'own-setting folds':>26s} {'held-out-setting folds':>28s}"]
    for name, c in result["candidates"].items():
        cells = []
        for kind in ("own_setting", "held_out_setting"):
            m = c.get(kind, {}).get("median")
            cells.append("—" if not m or m["speed_rmse"] is None else
                         f"{m['speed_rmse']:.3f} m/s / {m['gap_rmse']:.2f} m ({m['folds']})")
        lines.append(f"{name:12s} {cells[0]:>26s} {cells[1]:>28s}")
    lines.append(f"preferred: {result['preferred']}")
    return "\n".join(lines)


def run(setup, data) -> None:
    """Print the table of the trained experiment and write ``results/<exp>/setting_effect.json``."""
    result = compare(data.vehicles, calibrated_laws(setup, data.vehicles), data.step_length)
    report(setup, "setting_effect", result, format_table(result))


def main(argv: list[str] | None = None) -> int:
    return study_main("setting_effect", run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
