"""The IDM family: each vehicle's Intelligent Driver Model fitted on its own training files, federated by its parameters.

IDM (Treiber, Hennecke & Helbing 2000), acceleration from the state (gap s m, speed v m/s,
Δv = v_L − v m/s):

    a(s, v, Δv) = a_max·[1 − (v/v₀)^δ − (s*/s)²],   s* = s₀ + max(0, v·T − v·Δv/(2√(a_max·b))),

δ = 4, θ = (a_max m/s², b m/s², v₀ m/s, T s, s₀ m), the command clipped to the calibrated laws'
[A_MIN, A_MAX]. Fitted per vehicle by open-loop rollouts along the recorded leader (the rollout
of :mod:`federated.model.evaluation.rollout`: v[k+1] = max(0, v + a·dt), the gap by the trapezoid
rule), minimising ½·mean[(v − v_rec)² + w²·(gap − gap_rec)²] (w = 0.1, the calibrated law's weight)
from the best of seeded random starts, refined by bounded least squares
(``sim.recorded.calibration.least_squares_batched``).

Shared record φ = log θ (5,): the federation averages it as the calibrated law's (one round,
FedAvg weights N_v/ΣN), and Eq. 8 refits toward φ̄ with ω·‖φ − φ̄‖², ω one fleet value chosen
on two training folds per vehicle (:meth:`IDMFamily.choose_weight`, the calibrated law's rule).
Its predictive is N(a(x), s²), s the σ of the one-step residual on the vehicle's training steps.
"""
from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from sim.recorded.calibration import A_MAX, A_MIN, WINDOW, least_squares_batched, padded_batch, windows

from federated.model.families.protocol import Family
from federated.model.features import FeatureSpec, make_feature_spec
from federated.model.folds import training_folds

PARAMS = ("a_max", "b", "v0", "T", "s0")
LOWER = np.array([0.1, 0.1, 5.0, 0.1, 0.1])
UPPER = np.array([6.0, 9.0, 60.0, 4.0, 15.0])
START_LOW = np.array([0.5, 0.8, 20.0, 0.6, 1.0])
START_HIGH = np.array([2.5, 3.0, 40.0, 2.5, 6.0])
DELTA = 4.0  # IDM's acceleration exponent
MIN_GAP = 0.1  # m: the gap the interaction term reads at least (a vehicle at gap ≤ 0 brakes at A_MIN)
GAP_WEIGHT = 0.1
INPUTS = ("gap", "dv", "speed")
OMEGAS = (0.0, 1e-3, 1e-2, 1e-1, float("inf"))
PHI = "phi"


def idm_accel(theta: np.ndarray, gap: np.ndarray, dv: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """IDM's acceleration (m/s²) of parameter sets ``theta`` (..., 5) at states broadcast against them."""
    a, b, v0, T, s0 = (theta[..., i] for i in range(5))
    v = np.maximum(speed, 0.0)
    star = s0 + np.maximum(0.0, v * T - v * dv / (2.0 * np.sqrt(a * b)))
    acc = a * (1.0 - (v / v0) ** DELTA - (star / np.maximum(gap, MIN_GAP)) ** 2)
    return np.clip(acc, A_MIN, A_MAX)


def rollout(theta: np.ndarray, batch: dict, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Speeds and gaps (T, P, B) of P parameter sets (P, 5) rolled out on the padded tracks of ``batch``."""
    vl, sp, gp = batch["leader_speed"], batch["speed"], batch["gap"]
    T, B = vl.shape
    P = theta.shape[0]
    th = theta[:, None, :]
    speed, gap = np.empty((T, P, B)), np.empty((T, P, B))
    speed[0], gap[0] = sp[0][None], gp[0][None]
    vl_sum = vl[:-1] + vl[1:]
    for k in range(T - 1):
        a = idm_accel(th, gap[k], vl[k][None] - speed[k], speed[k])
        speed[k + 1] = np.maximum(0.0, speed[k] + a * dt)
        gap[k + 1] = gap[k] + dt * (vl_sum[k][None] - (speed[k] + speed[k + 1])) / 2.0
    return speed, gap


def fit(tracks, dt: float, *, starts: int = 2, candidates: int = 32, seed: int = 0, prior: np.ndarray | None = None,
        weight: float = 0.0, init=()) -> np.ndarray:
    """θ (5,) fitted to ``tracks`` by rollouts (module docstring); ``prior`` θ̄ with ``weight`` ω adds ω·‖log θ − log θ̄‖²."""
    batch = padded_batch(windows(list(tracks), np.inf, dt))
    m = batch["mask"]
    scale = 1.0 / math.sqrt(int(m.sum()))
    pull = math.sqrt(2.0 * weight) if prior is not None else 0.0
    phi_bar = np.log(prior) if prior is not None else None

    def residuals(theta: np.ndarray) -> np.ndarray:
        speeds, gaps = rollout(np.atleast_2d(theta), batch, dt)
        ev = (speeds - batch["speed"][:, None, :]).transpose(1, 0, 2)[:, m]
        eg = (gaps - batch["gap"][:, None, :]).transpose(1, 0, 2)[:, m]
        r = np.concatenate([ev, GAP_WEIGHT * eg], axis=1) * scale
        if pull > 0.0:
            r = np.concatenate([r, pull * (np.log(np.atleast_2d(theta)) - phi_bar)], axis=1)
        return np.where(np.isfinite(r), r, 1e3)

    rng = np.random.default_rng(seed)
    cand = START_LOW + rng.random((candidates, 5)) * (START_HIGH - START_LOW)
    extra = ([prior] if prior is not None else []) + [np.asarray(x, dtype=np.float64) for x in init]
    if extra:
        cand = np.vstack([np.clip(np.asarray(extra), LOWER, UPPER), cand])
    cost = 0.5 * (residuals(cand) ** 2).sum(axis=1)
    best = None
    for x0 in cand[np.argsort(cost, kind="stable")[:starts]]:
        res = least_squares_batched(residuals, x0, LOWER, UPPER)
        if best is None or res.cost < best.cost:
            best = res
    return np.asarray(best.x, dtype=np.float64)


def held_out_scores(theta: np.ndarray, tracks, dt: float) -> dict:
    """Pooled speed and gap RMSE of 60 s window rollouts of θ on ``tracks``, with their samples and crashes."""
    batch = padded_batch(windows(list(tracks), WINDOW, dt))
    speeds, gaps = rollout(theta[None], batch, dt)
    m = batch["mask"]
    ev, eg = (speeds[:, 0] - batch["speed"])[m], (gaps[:, 0] - batch["gap"])[m]
    g = np.where(m, gaps[:, 0], np.inf)
    return {"speed_rmse": float(np.sqrt(np.mean(ev ** 2))), "gap_rmse": float(np.sqrt(np.mean(eg ** 2))),
            "crashes": int((g.min(axis=0) < 0).sum()), "samples": int(m.sum())}


class IDMModel:
    """A vehicle's IDM as a driver model and learner (see the module docstring).

    ``trajectories``: its training trajectories (refits and ``residual_std`` read them; not saved).
    """

    kind = "idm"

    def __init__(self, theta, step_length: float, residual_std: float = 0.0, trajectories=(), seed: int = 0,
                 name: str = "idm"):
        self.theta = np.asarray(theta, dtype=np.float64).copy()
        self.own = self.theta.copy()
        self.step_length = float(step_length)
        self.residual_std = float(residual_std)
        self.trajectories = list(trajectories)
        self.seed = int(seed)
        self.name = name
        self.features: FeatureSpec = make_feature_spec("dynamic", INPUTS)
        self.about: dict = {}

    # -- the learner protocol
    def get_shared(self) -> dict[str, np.ndarray]:
        return {PHI: np.log(self.theta)}

    def set_shared(self, params) -> None:
        self.theta = np.exp(np.asarray(params[PHI], dtype=np.float64))

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return {PHI: (float(np.log(LOWER).min()) - 1.0, float(np.log(UPPER).max()) + 1.0)}

    def condition(self, z=None, t=None) -> None:
        """residual_std: σ of the one-step acceleration residual on the vehicle's own training steps."""
        res = [np.diff(tr.speed) / tr.step_length - self.accel_command(gap=tr.gap[:-1], speed=tr.speed[:-1],
                                                                        leader_speed=tr.leader_speed[:-1])
               for tr in self.trajectories]
        self.residual_std = float(np.std(np.concatenate(res))) if res else self.residual_std

    # -- the driver-model protocol
    def accel_command(self, *, gap, speed, leader_speed, **_) -> np.ndarray:
        """IDM's acceleration (m/s²) over the next step from follower-state arrays (the others unused)."""
        gap, speed, leader_speed = (np.atleast_1d(np.asarray(x, dtype=np.float64)) for x in (gap, speed, leader_speed))
        return idm_accel(self.theta, gap, leader_speed - speed, speed)

    def predict(self, x_raw: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x_raw, dtype=np.float64))
        return idm_accel(self.theta, x[:, 0], x[:, 1], x[:, 2])

    def predict_dist(self, x_raw: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        mean = self.predict(x_raw)
        return mean, np.full(mean.shape, self.residual_std ** 2 if noise else 0.0)

    def to_payload(self) -> dict:
        return {"kind": self.kind, "theta": dict(zip(PARAMS, self.theta.tolist())), "vehicle": self.name,
                "step_length": self.step_length, "features": self.features.to_dict(),
                "residual_std": self.residual_std}

    @classmethod
    def from_payload(cls, payload: dict) -> "IDMModel":
        theta = np.array([float(payload["theta"][k]) for k in PARAMS])
        if not (np.all(np.isfinite(theta)) and np.all(theta >= LOWER) and np.all(theta <= UPPER)):
            raise ValueError(f"IDM parameters {dict(zip(PARAMS, theta.tolist()))} outside {LOWER.tolist()} .. {UPPER.tolist()}")
        return cls(theta, float(payload["step_length"]), float(payload["residual_std"]), name=str(payload["vehicle"]))


@dataclass(frozen=True)
class IDMOptions:
    """``starts``: least-squares refinements of the best random starts (≥ 1)."""

    starts: int = 2

    def __post_init__(self):
        if isinstance(self.starts, bool) or not isinstance(self.starts, int) or self.starts < 1:
            raise ValueError(f"starts: must be an integer >= 1, got {self.starts!r}")


class IDMFamily(Family):
    """The IDM, calibrated per vehicle, federated and personalized by its parameters (module docstring)."""

    name = "idm"
    Options = IDMOptions
    record_key: ClassVar[str] = "fleet_idm"
    flower: ClassVar[bool] = False  # one-shot fits, ω chosen on every vehicle's folds in one place: in-process

    def template(self, vehicle: str, data, step_length: float, law=None) -> IDMModel:
        trajs = data.train_trajectories()
        seed = self.setup.experiment.seed if self.setup is not None else 0
        theta = fit(trajs, step_length, starts=self.options.starts, seed=seed)
        model = IDMModel(theta, step_length, trajectories=trajs, seed=seed, name=vehicle)
        model.condition()
        return model

    def rounds(self, rounds: int) -> int:
        return 1

    def train(self, models, zs, ts, steps, sgd, seeds, names, anchors=None, weight=0.0) -> list:
        """Each vehicle's own fit without anchors; with them refitted toward exp(anchor φ) with ω = ``weight``."""
        for i, model in enumerate(models):
            if anchors is None or weight == 0.0:
                model.theta = model.own.copy()
            elif np.isfinite(weight):
                prior = np.exp(np.asarray(anchors[i][PHI], dtype=np.float64))
                model.theta = fit(model.trajectories, model.step_length, starts=1, seed=model.seed, prior=prior,
                                  weight=weight, init=[model.own])
        return [[] for _ in models]

    def losses(self, models, zs, ts, cap, names) -> list[float]:
        out = []
        for model in models:
            res = [np.diff(tr.speed) / tr.step_length - model.accel_command(gap=tr.gap[:-1], speed=tr.speed[:-1],
                                                                             leader_speed=tr.leader_speed[:-1])
                   for tr in model.trajectories]
            out.append(float(np.mean(np.concatenate(res) ** 2)))
        return out

    def choose_weight(self, clients, params) -> tuple[float, dict]:
        """One fleet ω for Eq. 8 from two training folds per vehicle: the fold's own fit, the fold's fleet prior
        (the others' fits and the fold fit, weighted by training steps), each ω of :data:`OMEGAS` scored in 60 s
        windows of the held-out part; the ω with the lowest median speed RMSE among those with no more fold
        crashes than ω = 0 and a median gap RMSE within 10 % of ω = 0's."""
        thetas = {c.vehicle: c.model.own for c in clients}
        steps = {c.vehicle: c.num_examples for c in clients}
        table: dict[str, dict] = {}
        for c in clients:
            runs = {w: [] for w in OMEGAS}
            for _, train, held in training_folds(c.data, parts=2):
                own = fit(train, c.model.step_length, starts=1, seed=c.model.seed, init=[c.model.own])
                n = sum(t.speed.size - 1 for t in train)
                others = {**thetas, c.vehicle: own}
                w_ = np.array([float({**steps, c.vehicle: n}[v]) for v in sorted(others)])
                prior = np.exp((w_ / w_.sum()) @ np.log(np.array([others[v] for v in sorted(others)])))
                for w in OMEGAS:
                    theta = own if w == 0 else prior if np.isinf(w) else fit(
                        train, c.model.step_length, starts=1, seed=c.model.seed, prior=prior, weight=w, init=[own])
                    runs[w].append(held_out_scores(theta, held, c.model.step_length))
            table[c.vehicle] = {w: _pooled(r) for w, r in runs.items()}
        med = {w: {k: statistics.median(t[w][k] for t in table.values()) for k in ("speed_rmse", "gap_rmse")}
               for w in OMEGAS}
        crashes = {w: sum(t[w]["crashes"] for t in table.values()) for w in OMEGAS}
        ok = [w for w in OMEGAS if crashes[w] <= crashes[0.0] and med[w]["gap_rmse"] <= 1.1 * med[0.0]["gap_rmse"]]
        omega = min(ok, key=lambda w: (med[w]["speed_rmse"], w))
        record = {"prior": dict(zip(PARAMS, np.exp(np.asarray(params[PHI])).tolist())), "omega": omega,
                  "omegas": list(OMEGAS), "omega_folds": {v: {f"{w:g}": s for w, s in t.items()} for v, t in table.items()}}
        return omega, record

    @staticmethod
    def from_payload(payload: dict) -> IDMModel:
        return IDMModel.from_payload(payload)


def _pooled(scores) -> dict:
    n = np.array([s["samples"] for s in scores], dtype=np.float64)
    return {"speed_rmse": float(np.sqrt(np.sum(n * np.array([s["speed_rmse"] for s in scores]) ** 2) / n.sum())),
            "gap_rmse": float(np.sqrt(np.sum(n * np.array([s["gap_rmse"] for s in scores]) ** 2) / n.sum())),
            "crashes": int(sum(s["crashes"] for s in scores))}
