"""A GP on the residual of a car's law per headway setting: ``personalized_setting``.

The GP methods of a recorded experiment model the residual of the car's calibrated law,
which knows no headway setting. This model keeps the ``personalized`` GP of a car (its record
federated, then personalized on the car's own data, and its c_r, all as trained) and gives
it the setting-aware prior mean of ``calibrated_setting``
(:class:`~federated.model.kinds.setting_law.SettingLawModel`). For a segment of setting s the
model is

    a(z) = m_{v,s}(z) + c_r · r̂(z),   r̂ = the GP posterior mean of the residual,

m_{v,s} the car's law for s: its own λ_{v,s} where it drove s, the fleet's λ̄_s where it did
not, the calibrated law where s is unknown. With ``frame`` (chosen on training files,
:mod:`federated.model.selection.setting_frame`) the residual GP sees a segment in the reference
setting's frame: its gap input is gap/λ_s (:func:`in_reference_frame`), because the law of s
is the reference law there (k_s·(gap − λ_s·d*) = λ_s·k_s·(gap/λ_s − d*)), so what the GP
learned about the car around its reference equilibrium applies around the equilibrium of a
setting it never drove instead of at raw gaps it never saw. The conditioning set is drawn
again from the car's training rows as residuals of those laws, r_k = t_k − m_{v,s(k)}(z_k)
with z_k in that frame, s(k) the setting of the row's segment (the same rows ``personalized``
conditions on, the same cap). So the fleet's knowledge of a setting reaches a car that never
drove it through λ̄_s (parameters only) and the shared GP record; the car's own data correct
the law where it drove.

Nothing is chosen on test files: the GP record and c_r are those ``personalized`` chose on
training files, the laws those ``calibrated_setting`` chose on training files, the frame the
held-out-setting training folds' choice. Scoring binds each test trajectory to its setting
(:func:`federated.model.evaluation.uncertainty.one_step`, the rollout bands), as ``calibrated_setting``;
bare one-step rows carry no setting, so ``predict_dist`` and the string-stability platoon are the
GP on the calibrated law, the fallback of an unknown setting.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from federated.model.features import FeatureSpec, training_pairs
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.kinds.physics_mean import LawMean
from federated.model.kinds.setting_law import SettingLawModel

METHOD = "personalized_setting"
BASE = "personalized"  # the GP method whose record and c_r it keeps


def in_reference_frame(features: FeatureSpec, log_scale: float | None) -> FeatureSpec:
    """``features`` whose standardised gap is that of gap/λ (λ = exp ``log_scale``; None or 0: unchanged):
    the standardisation of the gap column scaled by λ, so the law's coefficients
    (:class:`~federated.model.kinds.physics_mean.LawMean`) stay exact in physical units."""
    if not log_scale or "gap" not in features.inputs:
        return features
    j, lam = features.inputs.index("gap"), math.exp(log_scale)
    centers, scales = list(features.centers), list(features.scales)
    centers[j], scales[j] = centers[j] * lam, scales[j] * lam
    return dataclasses.replace(features, centers=tuple(centers), scales=tuple(scales))


class SettingGPModel:
    """A car's residual GP (:class:`GPDriverModel` with its calibrated law as prior) and its law per
    setting; :meth:`for_setting` is the plain GP of one setting (what a segment is rolled out
    and replayed with)."""

    kind = "gp_physics_setting"

    def __init__(self, gp: GPDriverModel, laws: SettingLawModel, frame: bool = True):
        if frame and laws.effect != "distance":  # gap/λ_s is the reference frame only when λ scales all of d*
            raise ValueError(f"the setting's frame needs laws whose setting scales the whole desired distance, "
                             f"not {laws.effect!r}")
        if not isinstance(gp.prior, LawMean):
            raise ValueError("a setting-aware GP needs a GP with a law prior mean")
        self.gp, self.laws, self.frame = gp, laws, bool(frame)
        self.about: dict = {}

    def __getattr__(self, name: str):
        """Everything one-step (``predict_dist``, ``predict``, ``predictor``, ``features``, the record and the
        conditioning set for ``model_problem``, string stability) is the GP on the calibrated law's: a
        segment's setting is not known there (module docstring)."""
        if name in ("gp", "laws", "frame") or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.gp, name)

    def for_setting(self, setting: str | None) -> GPDriverModel:
        """The GP with the law of ``setting`` as its prior mean (the calibrated law for None or unknown),
        reading its inputs in the reference frame of ``setting`` with ``frame`` (:func:`in_reference_frame`)."""
        law = self.laws.class_for(setting)
        out = self.gp.with_law(law)
        log = self.laws.log_scales.get(setting) if setting and self.frame else None
        features = in_reference_frame(self.gp.features, log)
        if features is not self.gp.features:
            out.features, out.prior = features, LawMean(features, law, self.laws.step_length)
        return out

    def to_payload(self) -> dict:
        return {"kind": self.kind, "gp": self.gp.to_payload(), "laws": self.laws.to_payload(), "frame": self.frame}

    @classmethod
    def from_payload(cls, payload: dict) -> "SettingGPModel":
        gp = GPDriverModel.from_payload(payload["gp"])
        if gp.kind != "gp_physics":
            raise ValueError(f"gp: kind {gp.kind!r}, expected 'gp_physics'")
        return cls(gp, SettingLawModel.from_payload(payload["laws"]), bool(payload["frame"]))


def setting_gp(gp: GPDriverModel, laws: SettingLawModel, trajectories: Sequence, frame: bool = True) -> SettingGPModel:
    """``gp`` (trained, c_r chosen) conditioned again on the residuals of the car's laws per setting
    over its training ``trajectories``, in the order its own conditioning set was drawn from
    (:func:`federated.federation.builders.vehicle_arrays`: name order)."""
    model = SettingGPModel(gp, laws, frame)
    zs, rs = [], []
    for traj in trajectories:
        bound = model.for_setting(traj.setting)
        x, y = training_pairs(gp.features, traj, traj.step_length)
        z = bound.features.standardize_x(x)
        zs.append(z)
        rs.append(gp.features.standardize_y(y) - bound.law_mean(z))
    out = gp.with_law(gp.law)
    out.condition_residual(np.concatenate(zs), np.concatenate(rs))
    return SettingGPModel(out, laws, frame)


def setting_gps(gps: dict[str, GPDriverModel], laws: dict[str, SettingLawModel], vehicles,
                frame: bool = True) -> dict[str, SettingGPModel]:
    """car → :func:`setting_gp` for every car with both models (``vehicles``: car → VehicleData)."""
    return {car: setting_gp(gps[car], laws[car], vehicles[car].train_trajectories(), frame)
            for car in sorted(gps) if car in laws}
