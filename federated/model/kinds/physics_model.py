"""The ``calibrated`` driver model: a car's Eq. 1-2 class fitted to its training files.

Eq. 1-2 (``sim.sumo.controllers.LinearACC``): d* = v·τ* + δ*, u = k_s·(gap − d*) + k_v·(v_L − v)
+ k_a·a, with an actuator lag τ_a·ȧ = u − a when τ_a > 0. Over one step dt with the leader's
acceleration a_L held, the exact zero-order-hold map of that linear loop
(``sim.recorded.calibration.step_maps``) gives the end speed as an affine function of the state,

    v(t+dt) = c_g·gap + c_L·v_L + c_v·v + c_a·a + c_aL·a_L + c_1,

so the law's next-step acceleration (v(t+dt) − v)/dt is affine in the dynamic features
(gap, Δv = v_L − v, v, a_L, ā), the actuator state a estimated from the previous step's
applied acceleration ā (:func:`law_coefficients`). :class:`PhysicsDriverModel`
holds the class (the engine drives it with ``LinearACC(model.vehicle_class)``), that map
as ``accel_command`` and ``residual_std`` (m/s²), the standard deviation of the one-step
acceleration residual y − accel_command on the training data, y = (v[k+1] − v[k])/dt, for a
Gaussian residual model. Its file (``save_model``) is ``{"format": "drivefed-model/2",
"kind": "linear_acc", "class": VehicleClass.as_dict(), "vehicle": name, "features": ...,
"residual_std": ...}``. Scored by the exact rollout of ``sim.recorded.calibration``
(:meth:`PhysicsDriverModel.rollout`).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sim.recorded.calibration import calibrate, rollout_windows, step_maps
from sim.recorded.calibration import params_of
from sim.config.experiment import VehicleClass
from sim.sumo.controllers import LinearACC

from federated.model.features import FeatureSpec, inputs_from_state, make_feature_spec

#: The dynamic features the calibrated law (and the physics-mean GP) reads.
LAW_INPUTS = ("gap", "dv", "speed", "leader_accel", "accel")


def law_coefficients(vc: VehicleClass, dt: float) -> dict[str, float]:
    """Coefficients of the law's next-step acceleration, affine in the raw features (SI units).

    ``{"gap": 1/s², "dv": 1/s, "speed": 1/s, "leader_accel": −, "accel": −, "bias": m/s²}``:
    â = Σ_f coef_f·x_f + bias, where ``accel`` is ā, the acceleration applied over the
    previous step ((v[k] − v[k−1])/dt: the dataset column, what a rollout and the engine
    feed back). With actuator lag the law's state is the actuator's a(t_k), which ā lags by
    about half a step; it is estimated without memory by the midpoint correction

        a(t_k) ≈ ā + (dt/2)·ȧ = (1 − h)·ā + h·u,   h = dt/(2τ_a),   u = k_s·(gap − d*) + k_v·Δv + k_a·a(t_k)

    (measured on exp3_openacc_onefile's test windows: median speed RMSE 0.446 m/s against
    0.449 for the exact rollout that carries a(t_k), and 0.590 taking a(t_k) = ā).
    """
    lag = vc.actuator_lag > 0
    row = step_maps(params_of(vc)[None], dt, lag)[0, 0]  # v(dt) from [gap, v_L, v, (a), a_L, 1]
    g, vl, v = row[0], row[1], row[2]
    a, al, one = (row[3], row[4], row[5]) if lag else (0.0, row[3], row[4])
    coef_a = {"gap": 0.0, "v_L": 0.0, "v": 0.0, "abar": 0.0, "one": 0.0}  # a(t_k) in gap, v_L, v, ā, 1
    if lag:
        ks, kv, ka = vc.K
        h = dt / (2.0 * vc.actuator_lag)
        den = 1.0 - h * ka
        coef_a = {"gap": h * ks / den, "v_L": h * kv / den, "v": -h * (ks * vc.tau + kv) / den,
                  "abar": (1.0 - h) / den, "one": -h * ks * vc.delta / den}
    g, vl, v, one = g + a * coef_a["gap"], vl + a * coef_a["v_L"], v + a * coef_a["v"], one + a * coef_a["one"]
    return {"gap": g / dt, "dv": vl / dt, "speed": (vl + v - 1.0) / dt, "leader_accel": al / dt,
            "accel": a * coef_a["abar"] / dt, "bias": one / dt}


def law_accel(coef: dict[str, float], x: np.ndarray, inputs: Sequence[str]) -> np.ndarray:
    """â (m/s²) of raw feature rows ``x`` (n, len(inputs)); a feature the law needs must be among the inputs."""
    out = np.full(np.shape(x)[0], coef["bias"])
    for name, c in coef.items():
        if name == "bias" or c == 0.0:
            continue
        if name not in inputs:
            raise ValueError(f"the calibrated law needs input {name!r}; inputs are {list(inputs)}")
        out = out + c * np.asarray(x)[:, list(inputs).index(name)]
    return out


class PhysicsDriverModel:
    """A car's calibrated Eq. 1-2 class as a driver model (see the module docstring)."""

    kind = "linear_acc"

    def __init__(self, vehicle_class: VehicleClass, step_length: float, residual_std: float = 0.0,
                 features: FeatureSpec | None = None):
        self.vehicle_class = vehicle_class
        self.step_length = float(step_length)
        self.residual_std = float(residual_std)
        self.features = features if features is not None else make_feature_spec("dynamic", LAW_INPUTS)
        self.coefficients = law_coefficients(vehicle_class, self.step_length)

    def accel_command(self, **state: np.ndarray) -> np.ndarray:
        """The law's acceleration (m/s²) over the next step from follower-state arrays (``accel`` = ā, see :func:`law_coefficients`)."""
        x = inputs_from_state(make_feature_spec("dynamic", LAW_INPUTS), **state)
        return law_accel(self.coefficients, x, LAW_INPUTS)

    def predict_dist(self, x_raw: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Gaussian residual model of the law (the calibrated baseline's predictive), raw units.

        y | x ~ N(â(x), s²): mean the law's next-step acceleration (m/s², rows of ``x_raw`` in
        ``features.inputs`` order), s = ``residual_std`` (m/s², fitted on the training files).
        The law itself is deterministic: with ``noise`` False the (latent) variance is 0.
        """
        x = self.features.raw_inputs(x_raw)
        mean = law_accel(self.coefficients, x, self.features.inputs)
        return mean, np.full(mean.shape, self.residual_std ** 2 if noise else 0.0)

    def controller(self, seed: int = 0) -> LinearACC:
        """The law as a SUMO controller: ``LinearACC`` of its class (the exact ZOH integration it was fitted with)."""
        return LinearACC(self.vehicle_class, seed=seed)

    def rollout(self, tracks: Sequence, window: float = np.inf):
        """Exact open-loop rollouts (``sim.recorded.calibration.rollout_windows``) of whole tracks or ``window``-s windows."""
        return rollout_windows(self.vehicle_class, tracks, self.step_length, window)

    def to_payload(self) -> dict:
        return {"format": "drivefed-model/2", "kind": self.kind, "class": self.vehicle_class.as_dict(),
                "vehicle": self.vehicle_class.name, "step_length": self.step_length,
                "features": self.features.to_dict(), "residual_std": self.residual_std}

    @classmethod
    def from_payload(cls, payload: dict) -> "PhysicsDriverModel":
        c = dict(payload["class"])
        vc = VehicleClass(name=str(payload.get("vehicle", "calibrated")), K=tuple(float(k) for k in c.pop("K")),
                          **{k: float(v) for k, v in c.items()})
        return cls(vc, float(payload.get("step_length", 0.1)), float(payload["residual_std"]),
                   FeatureSpec.from_dict(payload["features"]))


def one_step_residual(model, trajectories: Sequence) -> np.ndarray:
    """y − â on every training step, y = (v[k+1] − v[k])/dt, â from the recorded state (m/s²); a law per
    headway setting (``for_setting``) gives each trajectory's â by the law of its ``setting``."""
    out = []
    for traj in trajectories:
        law = model.for_setting(getattr(traj, "setting", None)) if hasattr(model, "for_setting") else model
        a_hat = law.accel_command(gap=traj.gap[:-1], speed=traj.speed[:-1], leader_speed=traj.leader_speed[:-1],
                                    accel=traj.accel[:-1], leader_accel=traj.leader_accel[:-1])
        out.append(np.diff(traj.speed) / traj.step_length - a_hat)
    return np.concatenate(out)


def calibrate_model(vehicle: str, trajectories: Sequence, step_length: float, *, lag: bool = True,
                    fit_on: float = np.inf, gap_weight: float = 0.1, starts: int, seed: int = 0) -> PhysicsDriverModel:
    """Fit Eq. 1-2 to a car's training trajectories (``sim.recorded.calibration.calibrate``) → its model.

    Defaults: the variant ``studies.calibration_variants.Variant`` chose by leave-one-training-file-out
    (actuator lag, whole segments, gap weight 0.1).
    """
    cal = calibrate(list(trajectories), step_length, name=vehicle, lag=lag, fit_on=fit_on, gap_weight=gap_weight,
                    starts=starts, seed=seed)
    model = PhysicsDriverModel(cal.vehicle_class, step_length)
    model.residual_std = float(np.std(one_step_residual(model, trajectories)))
    return model
