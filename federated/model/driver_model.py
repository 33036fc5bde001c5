"""The driver-model protocol, and the files of every kind.

A driver model is a Gaussian predictor of the next step over the feature spec it reads
(:class:`DriverModel`, the way :mod:`sim.sumo.controllers` defines a controller). The kinds: the
GP (:class:`~federated.model.kinds.gp_driver.GPDriverModel`, its prior mean zero, linear or a
car's calibrated law), the calibrated Eq. 1-2 law
(:class:`~federated.model.kinds.physics_model.PhysicsDriverModel`) and the law per headway setting
(:class:`~federated.model.kinds.setting_law.SettingLawModel`). A trainable model (the GP) also
holds its shared parameters (a ``dict[str, np.ndarray]``, float64, the record that
federation trains, sends and averages) and a conditioning set for prediction; what the
client, the strategy, evaluation and replay rely on of it:

- ``get_shared() -> dict[str, np.ndarray]`` (copies), ``set_shared(params)``
- ``loss(params: dict[str, torch.Tensor], z, t) -> torch scalar``: the training loss
- ``spec``, ``mean``, ``kernel`` and ``nll_targets(z, t) -> torch tensor`` (optional): a GP of
  ``spec`` whose loss is ``scaled_nll(params, z, nll_targets(z, t), mean, kernel)``; such a model
  is trained with a fleet at once (:mod:`federated.model.gp.batched_training`) when its mean and
  kernel give the closed-form pieces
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
model's ``param_bounds``; a law whose coefficients are non-finite.
"""
from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from sim.base.atomic import write_atomic
from sim.config.arguments import ArgumentError

from federated import registry
from federated.model.features import FeatureSpec
from federated.model.gp.gaussian_process import GPSpec, initial_params
from federated.model.params import params_problem

FORMAT = "drivefed-model/2"  # /2 adds "about"; /1 files (before it) are refused: rerun `make train`
ABOUT_KEYS = ("experiment", "vehicle", "method", "preset", "sim_hash", "model_hash")


class ModelFileError(ValueError):
    """A model file is damaged, of another format or experiment, or holds bad parameters; names the file."""


@runtime_checkable
class DriverModel(Protocol):
    """What every driver model provides: a Gaussian predictor of the next step, a controller, a file."""

    kind: str
    features: FeatureSpec

    def predict_dist(self, x_raw: np.ndarray, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(mean, variance) of the target in physical units for raw inputs (n, dim)."""

    def accel_command(self, **state: np.ndarray) -> np.ndarray:
        """Acceleration (m/s²) over the next step from follower-state arrays."""

    def to_payload(self) -> dict:
        """The file's content (plain values and float64 tensors) but ``format`` and ``about``."""


def loader(kind: str):
    """What reads a model file of ``kind`` (``from_payload``): its family's, as registered
    (:func:`federated.registry.family_of_kind`; the built-ins: ``gp``, ``gp_physics``, ``linear_acc``,
    ``linear_acc_setting``, ``gp_physics_setting``, ``idm``)."""
    return registry.family_of_kind(kind)


def save_model(model, path: Path, about: dict | None = None) -> None:
    """Write a model file (any registered kind, :func:`loader`) atomically (temp file + os.replace);
    ``about``: see :data:`ABOUT_KEYS`, plain values (str, int, float, bool, None, lists and str-keyed
    dicts of them: what :func:`load_model` reads back).

    Refuses before writing anything (:class:`~sim.config.arguments.ArgumentError` naming the argument)
    what :func:`load_model` would refuse to read: an object that is not a driver model, a model
    with unusable parameters (:func:`model_problem`), an ``about`` of other values.
    """
    path = Path(path)
    if not isinstance(model, DriverModel):
        raise ArgumentError("model", f"must be a driver model (what federated.fit, federate or load_model give), got "
                                     f"{type(model).__name__}; nothing written to {path}")
    if about is not None and not isinstance(about, dict):
        raise ArgumentError("about", f"must be a dict or None, got {type(about).__name__}; nothing written to {path}")
    for key, value in (about or {}).items():
        problem = _plain_problem(value)
        if not isinstance(key, str) or problem:
            where = f"about[{key!r}]" if isinstance(key, str) else "about"
            raise ArgumentError(where, f"{problem or f'has a key {key!r} that is not a string'} (a model file holds "
                                       f"plain values: str, int, float, bool, None, lists and dicts); nothing written to {path}")
    payload = model.to_payload()
    if payload.get("kind") not in registry.names("kind"):
        raise ArgumentError("model", f"kind {payload.get('kind')!r} is none of the kinds a model file holds "
                                     f"({', '.join(sorted(registry.names('kind')))}); nothing written to {path}")
    problem = model_problem(model)
    if problem is not None:
        raise ArgumentError("model", f"{problem}: load_model would refuse the file; nothing written to {path}")
    buffer = io.BytesIO()
    payload.update(format=FORMAT, about=dict(about or {}))
    torch.save(payload, buffer)
    write_atomic(path, buffer.getvalue())


def _plain_problem(value, depth: int = 0) -> str | None:
    """Why ``value`` is not a plain value a model file's ``about`` can hold, or None."""
    if value is None or isinstance(value, (str, bool, int, float)):
        return None
    if depth < 16 and isinstance(value, (list, tuple)):
        return next(filter(None, (_plain_problem(v, depth + 1) for v in value)), None)
    if depth < 16 and isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            return "holds a dict with a key that is not a string"
        return next(filter(None, (_plain_problem(v, depth + 1) for v in value.values())), None)
    return f"holds a value of type {type(value).__name__}"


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


def load_model(path: Path, expect: dict | None = None) -> DriverModel:
    """Rebuild a driver model from a file written by :func:`save_model` (``weights_only=True``).

    ``expect``: values the file's ``about`` must have (e.g. experiment, vehicle, method,
    model_hash); a difference raises :class:`ModelFileError` naming the file and the key.
    """
    path = Path(path)
    payload = _read_payload(path)
    kind = payload.get("kind")
    try:
        read = loader(kind)
    except registry.PluginError:
        raise ModelFileError(f"{path}: unknown model kind {kind!r}; known: {sorted(registry.names('kind'))}") from None
    about = payload.get("about")
    if not isinstance(about, dict):
        raise ModelFileError(f"{path}: about: missing (a model file records what it belongs to)")
    for key, want in (expect or {}).items():
        if about.get(key) != want:
            raise ModelFileError(f"{path}: about.{key} is {about.get(key)!r}, expected {want!r}"
                                 " (the file belongs to another experiment, vehicle, method or training)")
    try:
        model = read.from_payload(payload)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ModelFileError(f"{path}: malformed model file ({type(exc).__name__}: {exc})") from None
    model.about = dict(about)
    problem = model_problem(model)
    if problem is not None:
        raise ModelFileError(f"{path}: {problem}")
    return model


def model_problem(model: DriverModel) -> str | None:
    """Why a loaded model is not usable, or None: a GP's parameters (finite, inside its
    ``param_bounds``) and conditioning set (shapes, finite); a law's coefficients (finite)."""
    if not hasattr(model, "get_shared"):  # a law: its coefficients
        coefficients = getattr(model, "coefficients", {})
        bad = sorted(k for k, v in coefficients.items() if not np.isfinite(v))
        if bad or not np.isfinite(getattr(model, "residual_std", 0.0)):
            return f"the calibrated law has non-finite values ({', '.join(bad) or 'residual_std'})"
        return None
    shared = model.get_shared()
    template = initial_params(model.spec) if isinstance(getattr(model, "spec", None), GPSpec) else shared
    problem = params_problem(shared, template, model.param_bounds())
    if problem is not None:
        return problem
    if getattr(model, "cond_z", None) is not None:
        n, dim = len(model.cond_t), model.spec.input_dim
        if model.cond_z.shape != (n, dim) or model.cond_t.shape != (n,):
            return f"cond_z/cond_t have shapes {model.cond_z.shape}/{model.cond_t.shape}, expected (n, {dim})/(n,)"
        if not (np.all(np.isfinite(model.cond_z)) and np.all(np.isfinite(model.cond_t))):
            return "cond_z/cond_t (conditioning data) have non-finite values (NaN/inf)"
    return None
