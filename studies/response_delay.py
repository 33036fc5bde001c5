"""A response delay as a candidate of the calibrated Eq. 1-2 law, chosen on training files only.

The shipped law (``sim.sumo.controllers.LinearACC``, :mod:`sim.recorded.calibration`) reacts at
once: τ_a·ȧ = u(t) − a, u = k_s·(gap − v·τ* − δ*) + k_v·(v_L − v). The candidate is a sampled
controller with a dead time of d steps (d·dt s) before the actuator lag: its command of step k
is computed from what it measured d steps earlier and held over the step,

    u_k = k_s·(gap_{k−d} − v_{k−d}·τ* − δ*) + k_v·(v_L,{k−d} − v_{k−d}),  clipped to [A_MIN, A_MAX],
    a_{k+1} = u_k + (a_k − u_k)·e,   v_{k+1} = v_k + dt·u_k + τ_a·(a_k − u_k)·(1 − e),   e = exp(−dt/τ_a),
    gap_{k+1} = gap_k + dt·((v_L,k + v_L,k+1) − (v_k + v_k+1))/2,

(exact for a command held over the step; before the rollout's first sample the delayed
measurement is its first, recorded one). d = 0 is the sampled twin of the shipped law.

Each candidate is fitted like the shipped law (speed and 0.1·gap residuals of open-loop rollouts
of whole segments, ``scipy.optimize.least_squares`` from the car's calibrated law) and scored by
leave-one-training-file-out (:func:`federated.model.folds.training_folds`): every training file of a
car held out in turn, the car refitted on the rest and the file rolled out in 60 s windows; the
shipped law is refitted the same way (:func:`sim.recorded.calibration.calibrate`, one refinement
from the same start). A delay is
preferred only when its median over the folds is lower than the shipped law's in speed RMSE, with
the gap RMSE not above it. The step-by-step rollout is a plain loop over time (a few numpy
operations a step over every parameter set and track at once): fast enough for a study of whole
training files; the shipped law's modal rollout has no dead time to carry.

``python -m studies.response_delay CONFIG`` (a trained ``[recorded]`` experiment: the calibrated
laws are read from its models) prints the table and writes ``results/<exp>/response_delay.json``.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from sim.datasets.trace import as_trace
from sim.recorded.calibration import (A_MAX, A_MIN, LOWER, UPPER, WINDOW, calibrate, least_squares_batched, padded_batch,
                                     params_of, score, windows)

from federated.data import VehicleData
from federated.model.folds import training_folds

from studies.trained import calibrated_laws, fold_medians, report, study_main

DELAYS = (0, 4, 8, 12)  # steps of dead time (0 to 1.2 s at 10 Hz)
SHIPPED = "shipped"  # the law without dead time, as make train fits it
FREE = [0, 1, 3, 4, 5]  # k_s, k_v, τ*, δ*, τ_a (k_a held at 0, as the shipped fit)
GAP_WEIGHT = 0.1


def rollout_delayed(theta: np.ndarray, batch: Mapping[str, np.ndarray], dt: float, delay: int) -> tuple[np.ndarray, np.ndarray]:
    """Speeds and gaps (T, P, B) of P parameter sets θ (P, 6) on the B tracks of ``batch``
    (:func:`sim.recorded.calibration.padded_batch`), each from its recorded state, with ``delay`` steps of dead time."""
    theta = np.atleast_2d(theta)
    T, B = batch["leader_speed"].shape
    ks, kv, tau, delta, lag = (theta[:, i][:, None] for i in (0, 1, 3, 4, 5))
    e = np.exp(-dt / lag)
    vl = batch["leader_speed"][:, None, :]
    v, a, g = (np.empty((T, theta.shape[0], B)) for _ in range(3))
    v[0], a[0], g[0] = batch["speed"][0], batch["accel"][0], batch["gap"][0]
    for k in range(T - 1):
        j = max(k - delay, 0)
        u = np.clip(ks * (g[j] - v[j] * tau - delta) + kv * (vl[j] - v[j]), A_MIN, A_MAX)
        a[k + 1] = u + (a[k] - u) * e
        v[k + 1] = np.maximum(v[k] + dt * u + lag * (a[k] - u) * (1 - e), 0.0)
        g[k + 1] = g[k] + dt / 2 * ((vl[k] + vl[k + 1]) - (v[k] + v[k + 1]))
    return v, g


def fit_delayed(tracks: Sequence, dt: float, init: Sequence[float], delay: int, max_nfev: int = 100) -> np.ndarray:
    """θ (6,) of the delayed law fitted on whole ``tracks`` from ``init`` (module docstring)."""
    batch = padded_batch([as_trace(t, step_length=dt) for t in tracks])
    m = batch["mask"]
    scale = 1.0 / np.sqrt(m.sum())
    base = np.asarray(init, dtype=np.float64)
    lo, hi = LOWER[FREE], UPPER[FREE]

    def full(x):
        th = np.repeat(base[None], x.shape[0], axis=0)
        th[:, FREE] = x
        th[:, 2] = 0.0
        return th

    def residuals(x):
        speeds, gaps = rollout_delayed(full(np.atleast_2d(x)), batch, dt, delay)
        r = np.concatenate([(speeds - batch["speed"][:, None]).transpose(1, 0, 2)[:, m],
                            GAP_WEIGHT * (gaps - batch["gap"][:, None]).transpose(1, 0, 2)[:, m]], axis=1) * scale
        return np.where(np.isfinite(r), r, 1e3)

    res = least_squares_batched(residuals, np.clip(base[FREE], lo, hi), lo, hi, max_nfev)
    return full(res.x[None])[0]


def window_scores(theta: np.ndarray, tracks: Sequence, dt: float, delay: int) -> dict:
    """Speed and gap RMSE of the delayed law over the 60 s windows of ``tracks``, pooled over their samples."""
    ws = windows(tracks, WINDOW, dt)
    batch = padded_batch(ws)
    m = batch["mask"]
    speeds, gaps = rollout_delayed(theta[None], batch, dt, delay)
    return {"speed_rmse": float(np.sqrt(np.mean((speeds[:, 0] - batch["speed"])[m] ** 2))),
            "gap_rmse": float(np.sqrt(np.mean((gaps[:, 0] - batch["gap"])[m] ** 2)))}


def folds(vehicles: Mapping[str, VehicleData], laws: Mapping[str, np.ndarray], dt: float, delay: int | None) -> dict:
    """fold "car/stem" → window scores of the held-out training file; ``delay`` None: the shipped law."""
    out = {}
    for car in sorted(vehicles):
        for stem, rest, held in training_folds(vehicles[car]):  # a car with one file: its halves
            if delay is None:  # the shipped law, its own (modal) rollout
                vc = calibrate(rest, dt, name=car, lag=True, starts=1, candidates=0, init=[laws[car]]).vehicle_class
                s = score(vc, held, dt, WINDOW)
                out[f"{car}/{stem}"] = {"speed_rmse": s.speed_rmse, "gap_rmse": s.gap_rmse}
            else:
                out[f"{car}/{stem}"] = window_scores(fit_delayed(rest, dt, laws[car], delay), held, dt, delay)
    return out


def compare(vehicles: Mapping[str, VehicleData], laws: Mapping[str, np.ndarray], dt: float,
            delays: Sequence[int] = DELAYS) -> dict:
    """Per candidate (the shipped law, each delay): its folds and their medians, and the one the folds prefer."""
    candidates = {SHIPPED: folds(vehicles, laws, dt, None)}
    for d in delays:
        candidates[f"delay_{d}"] = folds(vehicles, laws, dt, d)
    medians = {name: fold_medians(t) for name, t in candidates.items()}
    return {"window": WINDOW, "step_length": dt, "folds": candidates, "medians": medians,
            "preferred": preferred(medians)}


def preferred(medians: Mapping[str, dict]) -> str:
    """The lowest median speed RMSE among the delays that beat the shipped law with no higher gap RMSE; else the shipped law."""
    base = medians[SHIPPED]
    better = [n for n, m in medians.items() if n != SHIPPED and m["speed_rmse"] < base["speed_rmse"]
              and m["gap_rmse"] <= base["gap_rmse"]]
    return min(better, key=lambda n: medians[n]["speed_rmse"]) if better else SHIPPED


def format_table(result: Mapping) -> str:
    lines = [f"{'candidate':10s} {'median over folds (60 s windows)':>36s}"]
    for name, m in result["medians"].items():
        lines.append(f"{name:10s} {m['speed_rmse']:.3f} m/s / {m['gap_rmse']:.2f} m ({m['folds']} folds)")
    lines.append(f"preferred: {result['preferred']}")
    return "\n".join(lines)


def run(setup, data) -> None:
    """Print the table of the trained experiment and write ``results/<exp>/response_delay.json``."""
    laws = {car: params_of(law.vehicle_class) for car, law in calibrated_laws(setup, data.vehicles).items()}
    result = compare(data.vehicles, laws, data.step_length)
    report(setup, "response_delay", result, format_table(result))


def main(argv: list[str] | None = None) -> int:
    return study_main("response_delay", run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
