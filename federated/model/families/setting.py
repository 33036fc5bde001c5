"""The headway-setting families: the law per ACC setting, and the personalized GP on its residual.

Both train by procedures of their own (``fit_method``), not by the generic local / pooled /
strategy path, because each is built from other methods' results:

- :class:`SettingLawFamily` (``calibrated_setting``): each car's calibrated law with its desired
  distance scaled per headway setting, the fleet's FedAvg scale for a setting the car never drove,
  then pulled toward the fleet's law (:mod:`federated.model.kinds.setting_law`); metrics.json
  ``setting_law``. Needs every car's calibrated law and known settings in the training files.
- :class:`SettingGPFamily` (``personalized_setting``): each car's ``personalized`` GP (its record
  and c_r as trained) conditioned on the residuals of its law per setting
  (:mod:`federated.model.kinds.setting_gp`); whether its GP reads the gap in the setting's frame
  chosen on the held-out-setting folds (:mod:`federated.model.selection.setting_frame`);
  metrics.json ``setting_gp``. Trained when both the calibrated-prior ``personalized`` GPs and
  ``calibrated_setting`` were.
"""
from __future__ import annotations

from federated.model.families.protocol import Family
from federated.model.kinds import setting_gp, setting_law
from federated.model.kinds.setting_gp import SettingGPModel
from federated.model.kinds.setting_law import SettingLawModel
from federated.model.selection import setting_frame


class SettingLawFamily(Family):
    """The law per headway setting (see the module docstring)."""

    name = "setting_law"
    record_key = "setting_law"

    def problem(self) -> str | None:
        if getattr(self.setup, "prior", None) is None:
            return "the law per headway setting builds on recorded cars' calibrated laws: only on [recorded] data"
        return None

    def fit_method(self, spec, trainer, outcome) -> dict | None:
        """{car: law per setting}, or None when no training segment has a known setting."""
        laws = outcome.models.get(trainer.setup.prior_method) or trainer.laws
        got = setting_law.setting_laws(trainer.data.vehicles, laws, trainer.data.step_length,
                                       lag=trainer.setup.prior.calibration_lag)
        if got is None:
            return None
        outcome.records[self.record_key] = got.record
        return got.models

    @staticmethod
    def from_payload(payload: dict) -> SettingLawModel:
        return SettingLawModel.from_payload(payload)


class SettingGPFamily(Family):
    """The personalized GP on the residual of the law per setting (see the module docstring)."""

    name = "setting_gp"
    record_key = "setting_gp"

    def problem(self) -> str | None:
        if getattr(self.setup, "prior", None) is None:
            return "the setting-aware GP builds on recorded cars' laws per headway setting: only on [recorded] data"
        return None

    def fit_method(self, spec, trainer, outcome) -> dict | None:
        """{car: setting-aware GP}, or None when its inputs were not trained."""
        models = outcome.models
        gps, laws = models.get(setting_gp.BASE), models.get(setting_law.METHOD)
        if not gps or not laws or not all(m.kind == "gp_physics" for m in gps.values()):
            return None
        data = trainer.data
        table = setting_frame.frame_table(gps, laws, data.vehicles, outcome.records["setting_law"]["transfer_folds"],
                                          data.step_length)
        frame = setting_frame.choose_frame(table)
        outcome.records[self.record_key] = {"base": setting_gp.BASE, "frame": frame, "frame_folds": table}
        return setting_gp.setting_gps(gps, laws, data.vehicles, frame)

    @staticmethod
    def from_payload(payload: dict) -> SettingGPModel:
        return SettingGPModel.from_payload(payload)
