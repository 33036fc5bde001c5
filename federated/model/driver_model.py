"""Driver models behind one interface, and their files.

A driver model holds its shared parameters (a ``dict[str, np.ndarray]``, float64, the
record that federation trains, sends and averages), the feature spec it reads, and a
conditioning set for prediction. Interface (what the client, the strategy, evaluation and
replay rely on; another model kind joins by providing the same methods):

- ``get_shared() -> dict[str, np.ndarray]`` (copies), ``set_shared(params)``
- ``loss(params: dict[str, torch.Tensor], z, t) -> torch scalar``: the training loss
- ``param_bounds() -> dict[str, (lo, hi)]``: plausible box, used to reject wild replies
- ``train_box() -> dict[str, (lo, hi)]``: the (narrower) box training projects onto
- ``condition(z, t)``: fix the data predictions condition on (capped, copied)
- ``predict(x_raw) -> y_raw``: physical units in and out
- ``predict_dist(x_raw, noise=True) -> (mean, variance)``: the Gaussian predictive in
  physical units (variance in units²), the interface uncertainty scoring reads
- ``accel_command(gap=, speed=, leader_speed=, accel=, leader_accel=) -> accel`` (m/s²),
  for dynamic presets: the model as a controller law (batched arrays)

Files: :func:`save_model` writes ``torch.save({"format", "kind", "spec", "features",
"state_dict"})`` where ``state_dict`` maps parameter names and ``cond_z``/``cond_t`` (the
standardised conditioning set) to float64 tensors; everything else is plain str/int/float/
list, so :func:`load_model` reads it with ``torch.load(path, weights_only=True)``.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch

from sim.atomic import write_atomic

from federated.model.features import FeatureSpec, inputs_from_state
from federated.model.gp import DTYPE, GPPredictor, GPSpec, conditioning_indices, initial_params, param_bounds, scaled_nll, train_box

FORMAT = "drivefed-model/1"


class GPDriverModel:
    """The paper's GP driver model (:mod:`federated.model.gp`) with a zero or linear prior mean."""

    kind = "gp"

    def __init__(self, spec: GPSpec, features: FeatureSpec, params: dict[str, np.ndarray] | None = None):
        if spec.input_dim != features.dim:
            raise ValueError(f"GP input_dim {spec.input_dim} != number of features {features.dim}")
        self.spec = spec
        self.features = features
        self._params = {k: np.array(v, dtype=np.float64) for k, v in (params or initial_params(spec)).items()}
        self.cond_z: np.ndarray | None = None
        self.cond_t: np.ndarray | None = None
        self._predictor: GPPredictor | None = None

    # -- shared parameters -------------------------------------------------------------
    def get_shared(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._params.items()}

    def set_shared(self, params: dict[str, np.ndarray]) -> None:
        template = initial_params(self.spec)
        if set(params) != set(template):
            raise ValueError(f"parameter names {sorted(params)} != expected {sorted(template)}")
        for k, v in params.items():
            if np.shape(v) != template[k].shape:
                raise ValueError(f"parameter {k!r} has shape {np.shape(v)}, expected {template[k].shape}")
        self._params = {k: np.array(v, dtype=np.float64) for k, v in params.items()}
        self._predictor = None

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return param_bounds(self.spec)

    def train_box(self) -> dict[str, tuple[float, float]]:
        return train_box(self.spec)

    def loss(self, params: dict[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return scaled_nll(params, z, t)

    # -- prediction ----------------------------------------------------------------------
    def condition(self, z: np.ndarray, t: np.ndarray) -> None:
        """Condition predictions on (a capped, deterministic subset of) standardised data."""
        idx = conditioning_indices(len(t), self.spec.cond_cap)
        self.cond_z = np.array(np.asarray(z, dtype=np.float64)[idx], copy=True)
        self.cond_t = np.array(np.asarray(t, dtype=np.float64)[idx], copy=True)
        self._predictor = None

    def predictor(self) -> GPPredictor:
        if self.cond_z is None or self.cond_t is None:
            raise RuntimeError("model has no conditioning data: call condition(z, t) first")
        if self._predictor is None:
            self._predictor = GPPredictor(self._params, self.cond_z, self.cond_t)
        return self._predictor

    def predict_standardized(self, z: np.ndarray) -> np.ndarray:
        return self.predictor()(z)

    def predict(self, x_raw: np.ndarray) -> np.ndarray:
        """Posterior mean in physical units for raw inputs ``(n, dim)``."""
        z = self.features.standardize_x(np.atleast_2d(x_raw))
        return self.features.unstandardize_y(self.predictor()(z))

    def predict_dist(self, x_raw: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Predictive mean (target units) and variance (units², of y if ``noise`` else of f) for raw inputs."""
        z = self.features.standardize_x(np.atleast_2d(x_raw))
        mean, var = self.predictor().mean_and_variance(z, noise)
        return self.features.unstandardize_y(mean), var * self.features.target_scale**2

    def accel_command(self, **state: np.ndarray) -> np.ndarray:
        """Acceleration (m/s²) over the next step from follower-state arrays (dynamic presets)."""
        if not self.features.dynamic:
            raise ValueError(f"preset {self.features.preset!r} does not predict acceleration")
        return self.predict(inputs_from_state(self.features, **state))

    # -- files ---------------------------------------------------------------------------
    def to_payload(self) -> dict:
        state = {k: torch.as_tensor(v, dtype=DTYPE) for k, v in self._params.items()}
        if self.cond_z is not None and self.cond_t is not None:
            state["cond_z"] = torch.as_tensor(self.cond_z, dtype=DTYPE)
            state["cond_t"] = torch.as_tensor(self.cond_t, dtype=DTYPE)
        return {
            "format": FORMAT,
            "kind": self.kind,
            "spec": {"input_dim": self.spec.input_dim, "mean": self.spec.mean, "cond_cap": self.spec.cond_cap},
            "features": self.features.to_dict(),
            "state_dict": state,
        }

    @classmethod
    def from_payload(cls, payload: dict) -> "GPDriverModel":
        spec = GPSpec(**payload["spec"])
        features = FeatureSpec.from_dict(payload["features"])
        state = dict(payload["state_dict"])
        cond_z, cond_t = state.pop("cond_z", None), state.pop("cond_t", None)
        model = cls(spec, features)
        model.set_shared({k: v.numpy() for k, v in state.items()})
        if cond_z is not None and cond_t is not None:
            model.cond_z, model.cond_t = cond_z.numpy().copy(), cond_t.numpy().copy()
        return model


MODEL_KINDS = {"gp": GPDriverModel}


def save_model(model: GPDriverModel, path: Path) -> None:
    """Write a model file atomically (temp file + os.replace)."""
    buffer = io.BytesIO()
    torch.save(model.to_payload(), buffer)
    write_atomic(Path(path), buffer.getvalue())


def load_model(path: Path) -> GPDriverModel:
    """Rebuild a driver model from a file written by :func:`save_model` (``weights_only=True``)."""
    payload = torch.load(Path(path), weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path}: not a drivefed model file (format {FORMAT!r} expected)")
    kind = payload.get("kind")
    if kind not in MODEL_KINDS:
        raise ValueError(f"{path}: unknown model kind {kind!r}; known: {sorted(MODEL_KINDS)}")
    return MODEL_KINDS[kind].from_payload(payload)
