"""Post-hoc recalibration of a model's one-step predictive by cross-validation over its training files.

A Gaussian predictor (:mod:`federated.model.evaluation.uncertainty`: ``features``, ``predict_dist``)
gives N(μ, σ²) per step. On real data its standardized residuals u = (y − μ)/σ are not
N(0, 1): the reliability diagrams of every method are too wide at 10-60 % nominal, right
at 90-95 % and too narrow at 99 % — a leptokurtic u — and a car's test file can sit
further from its law than its training files do. The remedy fitted here, per (method, car),
from the car's **training files only**:

1. Folds: :func:`federated.model.folds.training_folds` (one held-out training file per
   fold; a car with one file, its first vs second halves), the folds the residual scale
   already uses.
2. Per fold the model is refitted *as far as it is fitted per car without θ*
   (:func:`fold_model`): a physics-mean GP (:class:`~federated.model.kinds.gp_driver.GPDriverModel` with a law prior mean)
   or plain GP is conditioned on the other folds' pairs (its σ_u² follows from that
   conditioning set), a ``linear_acc`` law (:class:`~federated.model.kinds.physics_model.PhysicsDriverModel`)
   takes residual_std = the std of its one-step residual on the other folds, a
   :class:`~federated.model.kinds.residual_gaussian.ResidualGaussian` its mean squared residual
   there, APFL's mix (:class:`~federated.model.kinds.gp_mixture.GPMixture`) each of its two GPs
   (α kept). Then u = (y − μ)/σ of the fold model's one-step predictions on the held-out file.
3. The u of all folds are pooled and the **rule** (fixed in advance, :func:`fit`): a
   Student-t on u with location 0 (the mean is not touched), scale s and degrees of freedom
   ν by maximum likelihood, ν on the grid :data:`NU_GRID` (∞ = Gaussian, s² = mean u²), s
   by a bounded 1-D search per ν. The recalibrated predictive is y = μ + s·σ·T_ν.

Why this rule. The scores asked for are NLPD (a proper score: the log likelihood of held-out
data) and interval coverage. Maximum likelihood on held-out fold residuals minimises
exactly the fold NLPD; with ν free it can thin the centre and widen the tails at once,
which no single variance factor can (a factor fitted for 95 % coverage, s = q₀.₉₅(|u|)/1.96,
would leave the 10-60 % intervals too wide and the 99 % too narrow); ν = ∞ keeps the
Gaussian variance-factor rule inside the family (its MLE factor), so a Gaussian u is not
forced into a t. The central p interval is μ ± t_ν⁻¹((1 + p)/2)·s·σ.

What the folds do not hold out (the same caveat as :mod:`federated.model.selection.residual_scale`):
θ (the residual GP's hyperparameters, trained on all training files, shared ones on the
fleet's), the car's law (calibrated on all its training files, so it has seen the held-out
file) and c_r (chosen on the same folds) are not refitted; only the conditioning set and
the residual variance are. The fold residuals are therefore optimistic — smaller than on a
truly new file — and s tends to be too small, never too large for that reason. For
``pooled`` the folds condition on the car's own other files, not on the fleet's pool its
final model conditions on. Test files are never read here (:func:`fold_residuals` takes the
car's :class:`~federated.data.VehicleData` and reads only its ``train`` segments).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import gammaln
from scipy.stats import t as student_t

from federated.data import VehicleData
from federated.model.features import training_pairs
from federated.model.kinds.gp_mixture import GPMixture
from federated.model.kinds.physics_model import PhysicsDriverModel, one_step_residual
from federated.model.kinds.setting_gp import SettingGPModel, setting_gp
from federated.model.kinds.residual_gaussian import ResidualGaussian
from federated.model.folds import training_folds
from federated.model.gp.training import single_threaded
from federated.model.evaluation.uncertainty import LEVELS, gaussian_scores, one_step

NU_GRID = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 15.0, 20.0, 30.0, 50.0, 100.0, math.inf)
SCALE_BOUNDS = (1e-3, 1e3)  # s searched in log space inside these bounds
RULE = "student_t_mle"


@dataclass(frozen=True)
class Recalibration:
    """y = μ + s·σ·T_ν (ν = inf: the Gaussian N(μ, s²σ²)); fitted on ``points`` fold residuals of ``folds`` folds."""

    scale: float
    nu: float
    points: int
    folds: int

    def as_record(self) -> dict:
        return {"rule": RULE, "scale": self.scale, "nu": None if math.isinf(self.nu) else self.nu,
                "points": self.points, "folds": self.folds}


def _arrays(model, trajs):
    xs, ys = zip(*(training_pairs(model.features, t, t.step_length) for t in trajs))
    return np.concatenate(xs), np.concatenate(ys)


def fold_model(model, train):
    """A copy of ``model`` refitted per car on the trajectories ``train`` (θ, law and c_r kept; module docstring)."""
    if isinstance(model, SettingGPModel):  # its GP conditioned on the residuals of each fold file's own setting law
        return setting_gp(model.gp, model.laws, train, model.frame)
    if isinstance(model, PhysicsDriverModel):
        out = copy.copy(model)
        out.residual_std = float(np.std(one_step_residual(model, train)))
        return out
    if isinstance(model, ResidualGaussian):
        return ResidualGaussian(model.features, model.mean_fn, *_arrays(model, train))
    if isinstance(model, GPMixture):  # APFL's mix: each of its GPs refitted, alpha kept
        return GPMixture(fold_model(model.personal, train), fold_model(model.global_, train), model.alpha)
    if hasattr(model, "condition"):  # a GP (a copy keeps its law prior and c_r)
        out = copy.deepcopy(model)
        x, y = _arrays(model, train)
        out.condition(model.features.standardize_x(x), model.features.standardize_y(y))
        return out
    raise TypeError(f"cannot refit a {type(model).__name__} on a fold")


def fold_residuals(model, vehicle: VehicleData) -> list[np.ndarray]:
    """Per fold, the standardized one-step residuals u = (y − μ)/σ of the fold model on its held-out training file."""
    out = []
    for _, train, held in training_folds(vehicle):
        m = fold_model(model, train)
        parts = [one_step(m, t) for t in held]
        mean, var, y = (np.concatenate([p[i] for p in parts]) for i in range(3))
        out.append((y - mean) / np.sqrt(var))
    return out


def t_nll(u: np.ndarray, scale: float, nu: float) -> float:
    """Mean negative log density of u under s·T_ν (ν = inf: N(0, s²)), nats/point."""
    u2 = (np.asarray(u, dtype=np.float64) / scale) ** 2
    if math.isinf(nu):
        return float(0.5 * math.log(2 * math.pi) + math.log(scale) + 0.5 * np.mean(u2))
    const = gammaln((nu + 1) / 2) - gammaln(nu / 2) - 0.5 * math.log(nu * math.pi)
    return float(-const + math.log(scale) + 0.5 * (nu + 1) * np.mean(np.log1p(u2 / nu)))


def fit(residuals) -> Recalibration:
    """The rule: (s, ν) maximising the likelihood of the pooled fold residuals (module docstring).

    ``residuals`` is a list of per-fold arrays (or one array). Ties in ν: the larger ν
    (the grid is walked from ∞ down and a smaller ν must be strictly better).
    """
    parts = [np.asarray(r, dtype=np.float64).ravel() for r in (residuals if isinstance(residuals, list) else [residuals])]
    u = np.concatenate(parts)
    u = u[np.isfinite(u)]
    if u.size < 2:
        return Recalibration(1.0, math.inf, int(u.size), len(parts))
    lo, hi = (math.log(b) for b in SCALE_BOUNDS)
    best = None
    for nu in sorted(NU_GRID, reverse=True):
        if math.isinf(nu):
            s = float(np.clip(math.sqrt(float(np.mean(u ** 2))), *SCALE_BOUNDS))
        else:
            r = minimize_scalar(lambda ls: t_nll(u, math.exp(ls), nu), bounds=(lo, hi), method="bounded",
                                options={"xatol": 1e-6})
            s = float(math.exp(r.x))
        val = t_nll(u, s, nu)
        if best is None or val < best[0] - 1e-12:
            best = (val, s, nu)
    return Recalibration(best[1], best[2], int(u.size), len(parts))


def scores(mean: np.ndarray, var: np.ndarray, y: np.ndarray, rec: Recalibration) -> dict:
    """:func:`federated.model.evaluation.uncertainty.gaussian_scores`' record under the recalibrated predictive.

    ν = inf: exactly ``gaussian_scores(mean, s²·var, y)``. Else y = μ + s·σ·T_ν: NLPD = mean of
    −log t_ν(u/s) + log(s·σ), coverage_p = fraction with |y − μ| ≤ t_ν⁻¹((1 + p)/2)·s·σ,
    width_p = mean 2·t_ν⁻¹((1 + p)/2)·s·σ.
    """
    mean, var, y = (np.asarray(a, dtype=np.float64) for a in (mean, var, y))
    if math.isinf(rec.nu):
        return gaussian_scores(mean, rec.scale ** 2 * var, y)
    sd = rec.scale * np.sqrt(var)
    absr = np.abs(y - mean)

    def q(p):
        return float(student_t.ppf(0.5 + p / 2.0, rec.nu))

    return {
        "points": int(np.size(y)),
        "nlpd": float(np.mean(-student_t.logpdf((y - mean) / sd, rec.nu) + np.log(sd))),
        "coverage_90": float(np.mean(absr <= q(0.90) * sd)),
        "coverage_95": float(np.mean(absr <= q(0.95) * sd)),
        "width_90": float(np.mean(2.0 * q(0.90) * sd)),
        "width_95": float(np.mean(2.0 * q(0.95) * sd)),
        "reliability": {f"{p:g}": float(np.mean(absr <= q(p) * sd)) for p in LEVELS},
    }


def fold_summary(residuals, rec: Recalibration) -> dict:
    """Training-fold evidence: pooled fold u scored raw (N(0, 1)) and recalibrated (in-sample for the latter)."""
    u = np.concatenate([np.asarray(r, dtype=np.float64).ravel() for r in residuals])
    zero, one = np.zeros_like(u), np.ones_like(u)
    raw, new = gaussian_scores(zero, one, u), scores(zero, one, u, rec)
    return {"raw": {k: raw[k] for k in ("nlpd", "coverage_95")}, "recalibrated": {k: new[k] for k in ("nlpd", "coverage_95")}}


@single_threaded()  # M ≤ 256 conditioning sets: intra-op threads only add synchronisation (as score_recorded)
def fit_models(models: dict, data) -> tuple[dict, dict]:
    """({method: {car: Recalibration}}, {method: {car: metrics record}}) for every model, training files only."""
    fitted, record = {}, {}
    for method, per_car in models.items():
        for car, model in per_car.items():
            res = fold_residuals(model, data.vehicles[car])
            rec = fit(res)
            fitted.setdefault(method, {})[car] = rec
            record.setdefault(method, {})[car] = {**rec.as_record(), "folds_scores": fold_summary(res, rec)}
    return fitted, record


@single_threaded()
def score_files(models: dict, data, fitted: dict) -> dict:
    """{method: {car: {test file: recalibrated one-step scores}}}, a file's segments pooled (as ``score_recorded``)."""
    out = {}
    for method, per_car in models.items():
        for car, model in per_car.items():
            for stem, segs in data.vehicles[car].segments("test").items():
                parts = [one_step(model, t) for t in segs]
                mean, var, y = (np.concatenate([p[i] for p in parts]) for i in range(3))
                out.setdefault(method, {}).setdefault(car, {})[stem] = scores(mean, var, y, fitted[method][car])
    return out
