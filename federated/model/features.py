"""Feature presets: which trajectory columns form the model input x and target y.

Standardisation uses **fixed physical scales declared here**, identical on every vehicle:
``z = (x - center) / scale`` per feature and ``t = (y - center) / scale`` for the target.
Nothing is computed from the data, so (i) no statistic of one vehicle's raw data leaves
it or enters another's model, and (ii) parameters that live in feature coordinates (the
shared mean weights, the length scales) mean the same thing on every vehicle, which is
what makes averaging them meaningful. Per-vehicle standardisation would put each
vehicle's weights in its own coordinates and their average would be meaningless.

Presets
- ``paper``: x = leader speed (m/s), y = AV speed (m/s); a static map (the paper's §4).
- ``dynamic``: x = (gap m, Δv = v_leader − v m/s, v m/s, leader acceleration m/s²),
  y = next-step acceleration ``(v[k+1] − v[k]) / dt`` (m/s²). The leader's acceleration
  over the step is part of the state the engine hands a controller (FollowerState,
  held constant over the step); with a stiff class (pole near −25 s⁻¹, shorter than a
  0.1 s step) the follower reacts to it within the step, so the one-step map needs it.
  A dynamic model drives closed-loop; it is evaluated by open-loop rollout
  (:mod:`federated.model.evaluation.rollout`).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from sim.config.arguments import ArgumentError

# name -> (center, scale) in SI units; physical, fleet-wide, fixed.
PHYSICAL_SCALES: dict[str, tuple[float, float]] = {
    "gap": (20.0, 10.0),  # m
    "dv": (0.0, 2.0),  # m/s, leader speed minus own speed
    "speed": (15.0, 5.0),  # m/s
    "leader_speed": (15.0, 5.0),  # m/s
    "leader_accel": (0.0, 1.0),  # m/s^2
    "accel": (0.0, 1.0),  # m/s^2, own acceleration at the start of the step
    "next_accel": (0.0, 1.0),  # m/s^2, target of the dynamic preset
}

PRESETS: dict[str, dict] = {
    "paper": {"inputs": ("leader_speed",), "target": "speed"},
    "dynamic": {"inputs": ("gap", "dv", "speed", "leader_accel"), "target": "next_accel"},
}
INPUT_FEATURES = ("gap", "dv", "speed", "leader_speed", "leader_accel", "accel")


@dataclass(frozen=True)
class FeatureSpec:
    """What a model reads and predicts, and the fixed scales that standardise them."""

    preset: str
    inputs: tuple[str, ...]
    target: str
    centers: tuple[float, ...]
    scales: tuple[float, ...]
    target_center: float
    target_scale: float

    @property
    def dim(self) -> int:
        return len(self.inputs)

    @property
    def dynamic(self) -> bool:
        """True when the model predicts acceleration from the state (drives closed-loop)."""
        return self.target == "next_accel"

    @cached_property
    def _x_scaling(self) -> tuple[np.ndarray, np.ndarray]:
        """(centers, scales) as arrays, made once: ``standardize_x`` runs every rollout step."""
        return np.asarray(self.centers), np.asarray(self.scales)

    def raw_inputs(self, x_raw) -> np.ndarray:
        """``x_raw`` (physical units, columns in ``inputs`` order) as a float64 (n, dim) array: a 1-d
        array is one row, or n values of a one-input spec. Another width raises
        :class:`~sim.config.arguments.ArgumentError` naming ``x_raw`` and the inputs."""
        x = np.asarray(x_raw, dtype=np.float64)
        if x.ndim == 1:
            x = x[:, None] if self.dim == 1 else x[None, :]
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ArgumentError("x_raw", f"must be (n, {self.dim}), one column a model input ({', '.join(self.inputs)}), "
                                         f"got shape {np.shape(x_raw)}")
        return x

    def standardize_x(self, x: np.ndarray) -> np.ndarray:
        centers, scales = self._x_scaling
        return (np.asarray(x, dtype=np.float64) - centers) / scales

    def standardize_y(self, y: np.ndarray) -> np.ndarray:
        return (np.asarray(y, dtype=np.float64) - self.target_center) / self.target_scale

    def unstandardize_y(self, t: np.ndarray) -> np.ndarray:
        return np.asarray(t, dtype=np.float64) * self.target_scale + self.target_center

    def to_dict(self) -> dict:
        return {
            "preset": self.preset,
            "inputs": list(self.inputs),
            "target": self.target,
            "centers": list(self.centers),
            "scales": list(self.scales),
            "target_center": self.target_center,
            "target_scale": self.target_scale,
        }

    @staticmethod
    def from_dict(d: dict) -> "FeatureSpec":
        return FeatureSpec(
            preset=str(d["preset"]),
            inputs=tuple(d["inputs"]),
            target=str(d["target"]),
            centers=tuple(float(c) for c in d["centers"]),
            scales=tuple(float(s) for s in d["scales"]),
            target_center=float(d["target_center"]),
            target_scale=float(d["target_scale"]),
        )


def make_feature_spec(preset: str, inputs: tuple[str, ...] | None = None) -> FeatureSpec:
    """The spec of a preset; ``inputs`` overrides the dynamic preset's input columns."""
    if preset not in PRESETS:
        raise ValueError(f"unknown feature preset {preset!r}; known: {sorted(PRESETS)}")
    chosen = tuple(inputs) if inputs is not None else PRESETS[preset]["inputs"]
    target = PRESETS[preset]["target"]
    return FeatureSpec(
        preset=preset,
        inputs=chosen,
        target=target,
        centers=tuple(PHYSICAL_SCALES[n][0] for n in chosen),
        scales=tuple(PHYSICAL_SCALES[n][1] for n in chosen),
        target_center=PHYSICAL_SCALES[target][0],
        target_scale=PHYSICAL_SCALES[target][1],
    )


def state_columns(
    gap: np.ndarray, speed: np.ndarray, leader_speed: np.ndarray, accel: np.ndarray, leader_accel: np.ndarray
) -> dict[str, np.ndarray]:
    """Every input feature from the follower state (arrays of equal shape, SI units)."""
    return {
        "gap": gap,
        "dv": leader_speed - speed,
        "speed": speed,
        "leader_speed": leader_speed,
        "leader_accel": leader_accel,
        "accel": accel,
    }


def inputs_from_state(spec: FeatureSpec, **state: np.ndarray) -> np.ndarray:
    """Raw (unstandardised) input matrix ``(n, dim)`` from follower-state arrays.

    Keywords: gap, speed, leader_speed, accel, leader_accel (see :func:`state_columns`).
    """
    cols = state_columns(**{k: np.atleast_1d(np.asarray(v, dtype=np.float64)) for k, v in state.items()})
    return np.stack([cols[name] for name in spec.inputs], axis=-1)


def training_pairs(spec: FeatureSpec, traj, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Raw (x, y) of one trajectory for a preset.

    ``traj`` has arrays ``gap, speed, leader_speed, accel, leader_accel`` (one per row).
    Paper: every row. Dynamic: rows 0..n-2 with y = (v[k+1] − v[k]) / dt.
    """
    x = inputs_from_state(
        spec,
        gap=traj.gap,
        speed=traj.speed,
        leader_speed=traj.leader_speed,
        accel=traj.accel,
        leader_accel=traj.leader_accel,
    )
    if spec.target == "speed":
        return x, np.asarray(traj.speed, dtype=np.float64).copy()
    y = np.diff(np.asarray(traj.speed, dtype=np.float64)) / dt
    return x[:-1], y


def stacked_pairs(spec: FeatureSpec, trajectories, step_length: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Raw (x, y) of several trajectories (:func:`training_pairs` each, ``step_length`` default
    each one's own), concatenated in the given order: a pair never spans two trajectories."""
    pairs = [training_pairs(spec, traj, traj.step_length if step_length is None else step_length)
             for traj in trajectories]
    if not pairs:
        raise ValueError("no trajectories")
    return np.concatenate([x for x, _ in pairs]), np.concatenate([y for _, y in pairs])
