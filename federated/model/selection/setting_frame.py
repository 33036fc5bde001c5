"""Whether ``personalized_setting`` reads the gap in the reference setting's frame: chosen on training files.

:mod:`federated.model.kinds.setting_gp` can give the residual GP a segment of setting s with
its gap as gap/λ_s (the frame where the law of s is the reference law) or as recorded. The
held-out-setting folds of ``calibrated_setting`` (``setting_law.transfer_table``: each setting
a car drove beside the reference held out, all its files of it; the car's law refitted on
the rest, the held-out setting at the other cars' λ̄) score both readings on the held-out
files in 60 s windows. The GP's record and c_r stay the car's ``personalized`` ones, trained
on all its training files (the residual-scale folds keep θ the same way); its conditioning
set is drawn from the rest, as residuals of the fold's laws. What a fold does not hold out:
that record, and the calibrated law of the car's unknown-setting segments.

The frame is used iff, over the folds, its median window speed RMSE is lower than the raw
gap's, its median gap RMSE within ``gap_tolerance`` of it, and it crashes no more windows
(no fold: the frame). Test files are never read here.
"""
from __future__ import annotations

from collections.abc import Mapping

from sim.recorded.calibration import WINDOW

from federated.data import VehicleData
from federated.model.evaluation.recorded_scoring import window_scores
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.kinds.setting_gp import setting_gp
from federated.model.kinds.setting_law import UNKNOWN, SettingLawModel, group_of, prefer

READINGS = {"frame": True, "raw": False}  # fold-table key → SettingGPModel.frame


def frame_table(gps: Mapping[str, GPDriverModel], laws: Mapping[str, SettingLawModel],
                vehicles: Mapping[str, VehicleData], folds: Mapping[str, dict], dt: float) -> dict[str, dict]:
    """car/setting → {"frame": window scores, "raw": window scores} (``recorded_scoring.pooled_scores``) of every
    held-out-setting fold in ``folds`` (metrics.json ``setting_law.transfer_folds``) whose car has a GP."""
    out = {}
    for key, row in folds.items():
        car, held_setting = key.split("/")
        if car not in gps or car not in laws:
            continue
        trajs = vehicles[car].train_trajectories()
        rest = [t for t in trajs if group_of(t) != held_setting]
        held = [t for t in trajs if group_of(t) == held_setting]
        logs = {g: float(v) for g, v in row["fold_log_scales"].items() if g != UNKNOWN}
        fold_laws = SettingLawModel(laws[car].vehicle_class, dt, row["fold_theta"],
                                    {**logs, held_setting: float(row["fleet_log_scale"])})
        out[key] = {name: window_scores(setting_gp(gps[car], fold_laws, rest, frame), {"held": held}, dt, WINDOW)["held"]
                    for name, frame in READINGS.items()}
    return out


def choose_frame(table: Mapping[str, dict], gap_tolerance: float = 0.10) -> bool:
    """The frame's rule (module docstring): the transfer choice's rule, ``setting_law.prefer``."""
    return prefer(table, "frame", "raw", gap_tolerance)
