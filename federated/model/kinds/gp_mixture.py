"""A vehicle's mix of two GP driver models: APFL's personalized model (Deng et al. 2020).

    mean(x) = α·μ_p(x) + (1 − α)·μ_g(x)
    var(x)  = α·(σ_p²(x) + μ_p(x)²) + (1 − α)·(σ_g²(x) + μ_g(x)²) − mean(x)²

μ_p, σ_p²: the vehicle's personal GP's predictive (mean, variance); μ_g, σ_g²: the global GP's
(θ̂ conditioned on the vehicle's data); α ∈ [0, 1] learned per vehicle. The variance is the
mixture's (a Gaussian of the two-component mixture's first two moments), so NLPD and coverage
score the mix as one predictive. Shared record (what a Flower node sends back):
``personal.<name>``, ``global.<name>`` and ``alpha`` (shape (1,)). File: kind ``"gp_mixture"``,
``alpha`` and the two GPs' own payloads (``personal``, ``global``).
"""
from __future__ import annotations

import numpy as np

from federated.model.features import inputs_from_state

PERSONAL, GLOBAL, ALPHA = "personal.", "global.", "alpha"


def split_record(params) -> tuple[dict, dict, float]:
    """(personal record, global record, α) of a mixture's shared record."""
    personal = {k[len(PERSONAL):]: np.asarray(v, dtype=np.float64) for k, v in params.items() if k.startswith(PERSONAL)}
    global_ = {k[len(GLOBAL):]: np.asarray(v, dtype=np.float64) for k, v in params.items() if k.startswith(GLOBAL)}
    return personal, global_, float(np.asarray(params[ALPHA]).reshape(-1)[0])


def mixture_record(personal, global_, alpha: float) -> dict[str, np.ndarray]:
    """The shared record of a mixture of ``personal`` and ``global_`` (records) with weight ``alpha``."""
    out = {PERSONAL + k: np.array(v, dtype=np.float64) for k, v in personal.items()}
    out.update({GLOBAL + k: np.array(v, dtype=np.float64) for k, v in global_.items()})
    out[ALPHA] = np.array([float(alpha)])
    return out


def mixture_bounds(bounds) -> dict[str, tuple[float, float]]:
    """The plausible box of a mixture's record from one GP's ``bounds``."""
    out = {PERSONAL + k: b for k, b in bounds.items()}
    out.update({GLOBAL + k: b for k, b in bounds.items()})
    out[ALPHA] = (0.0, 1.0)
    return out


class GPMixture:
    """α·personal + (1 − α)·global (see the module docstring); both conditioned GP driver models."""

    kind = "gp_mixture"

    def __init__(self, personal, global_, alpha: float):
        if not 0.0 <= float(alpha) <= 1.0:
            raise ValueError(f"alpha: must be in [0, 1], got {alpha!r}")
        self.personal, self.global_, self.alpha = personal, global_, float(alpha)
        self.features = personal.features
        self.about: dict = {}

    def get_shared(self) -> dict[str, np.ndarray]:
        return mixture_record(self.personal.get_shared(), self.global_.get_shared(), self.alpha)

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return mixture_bounds(self.personal.param_bounds())

    def predict_dist(self, x_raw: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        a = self.alpha
        mp, vp = self.personal.predict_dist(x_raw, noise)
        mg, vg = self.global_.predict_dist(x_raw, noise)
        mean = a * mp + (1.0 - a) * mg
        return mean, np.maximum(a * (vp + mp ** 2) + (1.0 - a) * (vg + mg ** 2) - mean ** 2, 0.0)

    def predict(self, x_raw: np.ndarray) -> np.ndarray:
        return self.alpha * self.personal.predict(x_raw) + (1.0 - self.alpha) * self.global_.predict(x_raw)

    def accel_command(self, **state: np.ndarray) -> np.ndarray:
        if not self.features.dynamic:
            raise ValueError(f"preset {self.features.preset!r} does not predict acceleration")
        return self.predict(inputs_from_state(self.features, **state))

    def to_payload(self) -> dict:
        return {"kind": self.kind, "alpha": self.alpha, "personal": self.personal.to_payload(),
                "global": self.global_.to_payload()}

    @classmethod
    def from_payload(cls, payload: dict, read) -> "GPMixture":
        """``read``: a component payload back to its model (the GP family's ``from_payload``)."""
        return cls(read(payload["personal"]), read(payload["global"]), float(payload["alpha"]))
