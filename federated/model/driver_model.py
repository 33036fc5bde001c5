"""Driver models behind one interface, and their files.

A driver model holds its shared parameters (a ``dict[str, np.ndarray]``, float64, the
record that federation trains, sends and averages), the feature spec it reads, and a
conditioning set for prediction. Interface (what the client, the strategy, evaluation and
replay rely on; another model kind joins by providing the same methods):

- ``get_shared() -> dict[str, np.ndarray]`` (copies), ``set_shared(params)``
- ``loss(params: dict[str, torch.Tensor], z, t) -> torch scalar``: the training loss
- ``spec`` and ``nll_targets(z, t) -> torch tensor`` (optional): a GP of ``spec`` whose loss
  is ``scaled_nll(params, z, nll_targets(z, t))``; such a model is trained with a fleet at
  once (:mod:`federated.model.batched_training`)
- ``param_bounds() -> dict[str, (lo, hi)]``: plausible box, used to reject wild replies
- ``train_box() -> dict[str, (lo, hi)]``: the (narrower) box training projects onto
- ``condition(z, t)``: fix the data predictions condition on (capped, copied)
- ``predict(x_raw) -> y_raw``: physical units in and out
- ``predict_dist(x_raw, noise=True) -> (mean, variance)``: the Gaussian predictive in
  physical units (variance in units²), the interface uncertainty scoring reads
- ``accel_command(gap=, speed=, leader_speed=, accel=, leader_accel=) -> accel`` (m/s²),
  for dynamic presets: the model as a controller law (batched arrays)

Files: :func:`save_model` writes ``torch.save({"format", "kind", "spec", "features",
"about", "state_dict"})`` where ``state_dict`` maps parameter names and ``cond_z``/``cond_t``
(the standardised conditioning set) to float64 tensors; ``about`` records what the file
belongs to (:data:`ABOUT_KEYS`: experiment, vehicle, method, preset, sim_hash, model_hash);
everything else is plain str/int/float/list, so :func:`load_model` reads it with
``torch.load(path, weights_only=True)``. :func:`load_model` refuses (:class:`ModelFileError`,
naming the file) a damaged file, another format, an ``about`` that differs from what the
caller expects, and parameters or conditioning data that are non-finite or outside the
model's :meth:`GPDriverModel.param_bounds`.
"""
from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import torch

from sim.atomic import write_atomic

from federated.model.features import FeatureSpec, inputs_from_state
from federated.model.gp import DTYPE, GPPredictor, GPSpec, conditioning_indices, initial_params, param_bounds, scaled_nll, train_box
from federated.model.params import as_record, params_problem
from federated.model.physics_mean import PhysicsMeanGP
from federated.model.physics_model import PhysicsDriverModel
from federated.model.setting_law import SettingLawModel

FORMAT = "drivefed-model/2"  # /2 adds "about"; /1 files (before it) are refused: rerun `make train`
ABOUT_KEYS = ("experiment", "vehicle", "method", "preset", "sim_hash", "model_hash")


class ModelFileError(ValueError):
    """A model file is damaged, of another format or experiment, or holds bad parameters; names the file."""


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
        self.about: dict = {}  # what the file it was loaded from belongs to (ABOUT_KEYS)

    # -- shared parameters -------------------------------------------------------------
    def get_shared(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._params.items()}

    def set_shared(self, params: dict[str, np.ndarray]) -> None:
        self._params = as_record(params, initial_params(self.spec))
        self._predictor = None

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return param_bounds(self.spec)

    def train_box(self) -> dict[str, tuple[float, float]]:
        return train_box(self.spec)

    def nll_targets(self, z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The targets the GP's scaled NLL reads: t itself (the batched trainer's protocol)."""
        return t

    def loss(self, params: dict[str, torch.Tensor], z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return scaled_nll(params, z, self.nll_targets(z, t))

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
        z, gp = self.dist_inputs(x_raw)
        return self.dist_from_gp(z, gp.mean_and_variance(z, noise=False), noise)

    def dist_inputs(self, x_raw: np.ndarray) -> tuple[np.ndarray, GPPredictor]:
        """(z standardised (n, dim), the GP predictor) that :meth:`predict_dist` evaluates."""
        return self.features.standardize_x(np.atleast_2d(x_raw)), self.predictor()

    def dist_from_gp(self, z: np.ndarray, gp: tuple[np.ndarray, np.ndarray], noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict_dist` from ``gp`` = the predictor's (posterior mean, latent variance) at z."""
        mean, latent = gp
        var = latent + self.predictor().noise_var if noise else latent
        return self.features.unstandardize_y(mean), var * self.features.target_scale**2

    def accel_command(self, **state: np.ndarray) -> np.ndarray:
        """Acceleration (m/s²) over the next step from follower-state arrays (dynamic presets)."""
        if not self.features.dynamic:
            raise ValueError(f"preset {self.features.preset!r} does not predict acceleration")
        return self.predict(inputs_from_state(self.features, **state))

    # -- files ---------------------------------------------------------------------------
    def to_payload(self, about: dict | None = None) -> dict:
        """The file's content; ``about`` (str values of :data:`ABOUT_KEYS`) says what it belongs to."""
        state = {k: torch.as_tensor(v, dtype=DTYPE) for k, v in self._params.items()}
        if self.cond_z is not None and self.cond_t is not None:
            state["cond_z"] = torch.as_tensor(self.cond_z, dtype=DTYPE)
            state["cond_t"] = torch.as_tensor(self.cond_t, dtype=DTYPE)
        return {
            "format": FORMAT,
            "kind": self.kind,
            "spec": {"input_dim": self.spec.input_dim, "mean": self.spec.mean, "cond_cap": self.spec.cond_cap},
            "features": self.features.to_dict(),
            "about": dict(about or {}),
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


#: Every model kind a file may hold: the GP, the calibrated Eq. 1-2 law (``linear_acc``), the
#: GP on the residual of that law (``gp_physics``), the law per headway setting (``linear_acc_setting``).
MODEL_KINDS = {"gp": GPDriverModel, PhysicsDriverModel.kind: PhysicsDriverModel, PhysicsMeanGP.kind: PhysicsMeanGP,
               SettingLawModel.kind: SettingLawModel}


def save_model(model, path: Path, about: dict | None = None) -> None:
    """Write a model file (any kind of :data:`MODEL_KINDS`) atomically (temp file + os.replace);
    ``about``: see :data:`ABOUT_KEYS`."""
    buffer = io.BytesIO()
    payload = model.to_payload()
    payload.update(format=FORMAT, about=dict(about or {}))
    torch.save(payload, buffer)
    write_atomic(Path(path), buffer.getvalue())


def _read_payload(path: Path) -> dict:
    if not path.is_file():
        raise ModelFileError(f"{path}: model file missing" + (" (a folder)" if path.is_dir() else ""))
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic != b"PK\x03\x04":
        raise ModelFileError(f"{path}: not a drivefed model file (not a zip archive as torch.save writes; damaged?)")
    if not zipfile.is_zipfile(path):
        raise ModelFileError(f"{path}: damaged model file (truncated: the zip archive has no central directory)")
    try:
        payload = torch.load(path, weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, KeyError, EOFError... for damage
        reason = str(exc).split(". ")[0] or type(exc).__name__
        raise ModelFileError(f"{path}: damaged model file ({type(exc).__name__}: {reason})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ModelFileError(f"{path}: format {found!r}, expected {FORMAT!r} (rerun `make train` to rewrite it)")
    return payload


def load_model(path: Path, expect: dict | None = None) -> GPDriverModel:
    """Rebuild a driver model from a file written by :func:`save_model` (``weights_only=True``).

    ``expect``: values the file's ``about`` must have (e.g. experiment, vehicle, method,
    model_hash); a difference raises :class:`ModelFileError` naming the file and the key.
    """
    path = Path(path)
    payload = _read_payload(path)
    kind = payload.get("kind")
    if kind not in MODEL_KINDS:
        raise ModelFileError(f"{path}: unknown model kind {kind!r}; known: {sorted(MODEL_KINDS)}")
    about = payload.get("about")
    if not isinstance(about, dict):
        raise ModelFileError(f"{path}: about: missing (a model file records what it belongs to)")
    for key, want in (expect or {}).items():
        if about.get(key) != want:
            raise ModelFileError(f"{path}: about.{key} is {about.get(key)!r}, expected {want!r}"
                                 " (the file belongs to another experiment, vehicle, method or training)")
    try:
        model = MODEL_KINDS[kind].from_payload(payload)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ModelFileError(f"{path}: malformed model file ({type(exc).__name__}: {exc})") from None
    model.about = dict(about)
    if kind != "gp":  # the physics kinds carry a fixed law (and, gp_physics, a residual GP checked by its loss)
        return model
    problem = params_problem(model.get_shared(), initial_params(model.spec), model.param_bounds())
    if problem is not None:
        raise ModelFileError(f"{path}: {problem}")
    if model.cond_z is not None:
        n, dim = len(model.cond_t), model.spec.input_dim
        if model.cond_z.shape != (n, dim) or model.cond_t.shape != (n,):
            raise ModelFileError(f"{path}: cond_z/cond_t have shapes {model.cond_z.shape}/{model.cond_t.shape}, "
                                 f"expected (n, {dim})/(n,)")
        if not (np.all(np.isfinite(model.cond_z)) and np.all(np.isfinite(model.cond_t))):
            raise ModelFileError(f"{path}: cond_z/cond_t (conditioning data) have non-finite values (NaN/inf)")
    return model
