"""Scores of a driver model on recorded test files: open-loop rollouts, whole and in 60 s windows.

A rollout starts from the recorded state (gap, v, a) of a segment or of a window and feeds
the model's own speed and gap back along the recorded leader (the update of
:mod:`federated.model.evaluation.rollout`, batched over rollouts):

    v[k+1] = max(0, v[k] + â_k·dt),   gap[k+1] = gap[k] + dt·((v_L[k] + v_L[k+1]) − (v[k] + v[k+1]))/2,

â_k = ``model.accel_command(state_k)``, the state's ``accel`` the previous applied
acceleration (the dataset's ``accel`` column at the start). The calibrated class
(:class:`~federated.model.kinds.physics_model.PhysicsDriverModel`) is rolled out by its exact
ZOH map instead (``sim.recorded.calibration.rollout_windows``, its actuator state carried).

Per (car, test file), the file's segments scored together: speed RMSE (m/s) and gap RMSE
(m) pooled over every sample of every rollout, over whole segments and over
:data:`WINDOW`-s windows (``sim.recorded.calibration.windows``: consecutive, each from the recorded
state; the headline), and the number of rollouts whose gap goes below 0 (a crash).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim.datasets.trace import Trace, as_trace
from sim.recorded.calibration import WINDOW, windows

from federated.model.evaluation.rollout import feedback_rollout, mean_step
from federated.model.kinds.setting_law import by_setting



@dataclass(frozen=True)
class Rollout:
    """One rollout: the recorded stretch and the model's speed (m/s) and gap (m), arrays (T,)."""

    track: Trace
    speed: np.ndarray
    gap: np.ndarray

    @property
    def crashed(self) -> bool:
        return bool(self.gap.min() < 0.0)


def batched_rollout(accel_fn, tracks: Sequence[Trace], dt: float) -> list[Rollout]:
    """Roll ``accel_fn`` (keyword arrays (B,) → (B,) m/s²) out on every track at once, each from its recorded state."""
    tracks = [as_trace(t, step_length=dt) for t in tracks]
    if not tracks:
        return []
    T = max(t.rows for t in tracks)
    B = len(tracks)

    def padded(name: str) -> np.ndarray:
        out = np.empty((T, B))
        for j, t in enumerate(tracks):
            x = getattr(t, name)
            out[: t.rows, j], out[t.rows:, j] = x, x[-1]
        return out

    vl, al = padded("leader_speed"), padded("leader_accel")
    speed, gap = np.empty((T, B)), np.empty((T, B))
    speed[0] = [t.speed[0] for t in tracks]
    gap[0] = [t.gap[0] for t in tracks]
    a_prev = np.array([t.accel[0] for t in tracks], dtype=np.float64)
    feedback_rollout(mean_step(accel_fn, B), vl, al, dt, speed, gap, a_prev)
    return [Rollout(t, speed[: t.rows, j].copy(), gap[: t.rows, j].copy()) for j, t in enumerate(tracks)]


def rollouts(model, segments: Sequence, dt: float, window: float = np.inf) -> list[Rollout]:
    """The model's rollouts on ``segments`` (whole for inf, else ``window``-s windows from the recorded state)."""
    return model_rollouts(model, windows(segments, window, dt), dt)


def pooled_scores(runs: Sequence[Rollout]) -> dict:
    """{"speed_rmse" m/s, "gap_rmse" m, "crashes", "rollouts"} pooled over every sample of ``runs``."""
    ev = np.concatenate([r.speed - r.track.speed for r in runs])
    eg = np.concatenate([r.gap - r.track.gap for r in runs])
    return {"speed_rmse": float(np.sqrt(np.mean(ev ** 2))), "gap_rmse": float(np.sqrt(np.mean(eg ** 2))),
            "crashes": int(sum(r.crashed for r in runs)), "rollouts": len(runs)}


def _entry(whole: Sequence[Rollout], wins: Sequence[Rollout]) -> dict:
    w, s = pooled_scores(whole), pooled_scores(wins)
    return {"speed_rmse_whole": w["speed_rmse"], "gap_rmse_whole": w["gap_rmse"], "crashes_whole": w["crashes"],
            "speed_rmse_windows": s["speed_rmse"], "gap_rmse_windows": s["gap_rmse"], "crashes_windows": s["crashes"],
            "windows": s["rollouts"]}


def score_file(model, segments: Sequence, dt: float, window: float = WINDOW) -> tuple[dict, list[Rollout]]:
    """A test file's entry of metrics.json ``recorded`` and its whole-segment rollouts (for figures).

    ``{"speed_rmse_whole", "gap_rmse_whole", "crashes_whole", "speed_rmse_windows",
    "gap_rmse_windows", "crashes_windows", "windows"}`` (m/s, m, counts).
    """
    return score_files(model, {"": segments}, dt, window)[""]


def model_rollouts(model, tracks: Sequence, dt: float) -> list[Rollout]:
    """Every track rolled out by ``model`` from its recorded state, in one batch: a calibrated
    class (``rollout`` + ``vehicle_class``) by its exact map; a model per headway setting without
    its own rollout (``for_setting``: the setting-aware GP) each track by its setting's model, one
    batch a setting; any other model by :func:`batched_rollout`."""
    if hasattr(model, "rollout") and hasattr(model, "vehicle_class"):
        return [Rollout(r.track, r.speed, r.gap) for r in model.rollout(tracks)]
    if hasattr(model, "for_setting"):
        return by_setting([as_trace(t, step_length=dt) for t in tracks],
                          lambda s, group: model_rollouts(model.for_setting(s), group, dt))
    return batched_rollout(model.accel_command, tracks, dt)


def score_files(model, files: dict[str, Sequence], dt: float, window: float = WINDOW) -> dict[str, tuple[dict, list[Rollout]]]:
    """:func:`score_file` of every file (stem → segments), all rollouts of the model in one batch."""
    pieces = []  # (stem, is_window, track)
    for stem, segs in files.items():
        pieces += [(stem, False, t) for t in (as_trace(s, step_length=dt) for s in segs)]
        pieces += [(stem, True, t) for t in windows(segs, window, dt)]
    if not pieces:
        return {}
    runs = model_rollouts(model, [p[2] for p in pieces], dt)
    out = {}
    for stem in files:
        whole = [r for p, r in zip(pieces, runs) if p[0] == stem and not p[1]]
        wins = [r for p, r in zip(pieces, runs) if p[0] == stem and p[1]]
        out[stem] = (_entry(whole, wins), whole)
    return out


def window_scores(model, files: dict[str, Sequence], dt: float, window: float = WINDOW) -> dict[str, dict]:
    """stem → :func:`pooled_scores` of the model's ``window``-s windows alone (the headline of :func:`score_files`,
    without the whole-segment rollouts), every file's windows in one batch."""
    pieces = [(stem, t) for stem, segs in files.items() for t in windows(segs, window, dt)]
    if not pieces:
        return {}
    runs = model_rollouts(model, [p[1] for p in pieces], dt)
    return {stem: pooled_scores([r for p, r in zip(pieces, runs) if p[0] == stem]) for stem in files}
