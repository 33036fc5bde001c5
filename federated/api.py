"""The library surface of ``federated``: driver models fitted, federated and rolled out on arrays.

Thin functions over the pipeline's own parts (docs/library.md), for a notebook or a
script: no config file, no datasets on disk.

- :func:`training_arrays`: raw (x, y) of trajectories in memory (``sim.run_scenario``'s or
  a dataset's), the pairs :func:`federated.model.features.training_pairs` makes;
- :func:`fit`: one vehicle's local model of a family (default the GP), trained on its own (x, y)
  (the pipeline's ``local`` sharing, :meth:`~federated.federation.client.VehicleClient.train_local`);
- :func:`federate`: Algorithm 1 over vehicles' (x, y) in this process with a registered strategy
  (default FedAvg; DP-FedAvg with ``settings.dp``), then each vehicle's federated and personalized
  (Eq. 8) model;
- :func:`rollout`: open-loop rollout of a dynamic model along a trajectory's leader;
- :func:`controller`: a model as a ``sim`` controller, to drive it in SUMO (``sim.Follower``).

Arrays are in physical units (SI: m, m/s, m/s²); the fixed standardisation of the feature
spec is applied inside. Settings are :class:`federated.config.FederatedConfig` (the
``[federated]`` table: rounds S, local_steps U, lr η, batch_size b, optimizer, ω,
personalization_steps, seed, min_replies, dp). A bad argument raises
:class:`~sim.config.arguments.ArgumentError` (a ValueError) naming it, in the words a config
file's error uses for the same key.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from sim.config.arguments import ArgumentError, integer, one_of
from sim.datasets.trace import trace_argument, trace_list

from federated import registry
from federated.config import FederatedConfig
from federated.federation.builders import client_settings, make_strategy
from federated.federation.client import VehicleClient
from federated.federation.inprocess import RoundRecord, run_inprocess
from federated.model.driver_model import DriverModel
from federated.model.features import PRESETS, FeatureSpec, make_feature_spec, stacked_pairs
from federated.model.evaluation import scoring
from federated.model.evaluation.rollout import RolloutResult
from federated.replay.learned_controller import LearnedController

MEANS = ("zero", "linear")  # the GP's prior mean: zero, or linear in the standardised inputs (shared weights)


def feature_spec(features: str | FeatureSpec) -> FeatureSpec:
    """A :class:`FeatureSpec` from a preset name ("paper" | "dynamic") or a spec (returned as it is)."""
    if isinstance(features, FeatureSpec):
        return features
    return make_feature_spec(one_of("features", features, tuple(PRESETS)))


def _settings(settings) -> FederatedConfig:
    """``settings``: a FederatedConfig (None: the defaults)."""
    if settings is None:
        return FederatedConfig()
    if not isinstance(settings, FederatedConfig):
        hint = " (FederatedConfig(**settings) makes one of a dict)" if isinstance(settings, Mapping) else ""
        raise ArgumentError("settings", f"must be a federated.FederatedConfig, got {type(settings).__name__}{hint}")
    return settings


def _model(model) -> DriverModel:
    """``model``: a driver model (what fit, federate and load_model give)."""
    if not isinstance(model, DriverModel):
        raise ArgumentError("model", "must be a driver model (what federated.fit, federate or load_model give), "
                                     f"got {type(model).__name__}")
    return model


def _finite(argument: str, values: np.ndarray, names: tuple[str, ...] = ()) -> None:
    bad = np.argwhere(~np.isfinite(values))
    if bad.size:
        at = tuple(int(i) for i in bad[0])
        column = f", column {at[1]} ({names[at[1]]})" if len(at) == 2 and names else ""
        raise ArgumentError(argument, f"row {at[0]}{column} is {values[at]}: training pairs must be finite "
                                      "(drop the rows that hold NaN or inf)")


def _pairs(argument: str, x, y, spec: FeatureSpec) -> tuple[np.ndarray, np.ndarray]:
    """Raw (x (n, d), y (n,)) of one vehicle checked: numeric, matching shapes, finite; ``argument``
    prefixes the names (``data['car1'] `` for one vehicle of federate)."""
    arrays = []
    for name, value in (("x", x), ("y", y)):
        try:
            arrays.append(np.asarray(value, dtype=np.float64))
        except (TypeError, ValueError):
            raise ArgumentError(f"{argument}{name}", f"must be a numeric array, got {type(value).__name__}") from None
    x, y = arrays
    if x.ndim == 1 and spec.dim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != spec.dim or not x.shape[0]:
        raise ArgumentError(f"{argument}x", f"must be (n, {spec.dim}) with n >= 1 for inputs {spec.inputs}, got shape {x.shape}")
    if y.shape != (x.shape[0],):
        raise ArgumentError(f"{argument}y", f"must be ({x.shape[0]},), one target a row of x, got shape {y.shape}")
    _finite(f"{argument}x", x, spec.inputs)
    _finite(f"{argument}y", y)
    return x, y


def training_arrays(trajectories, features: str | FeatureSpec = "dynamic") -> tuple[np.ndarray, np.ndarray]:
    """Raw (x (n, d), y (n,)) training pairs of one trajectory or a list, concatenated in order.

    A trajectory is a ``sim.sumo.engine.Trajectory`` of one follower (``sim.run_scenario``) or a
    trace (:class:`sim.datasets.trace.Trace`, what a dataset file reads back as). ``dynamic``: x = (gap m, Δv m/s, v m/s,
    leader accel m/s²) at rows 0..T-2, y = (v[k+1] − v[k])/dt m/s² (a pair never spans two
    trajectories); ``paper``: x = leader speed, y = speed (m/s), every row.
    """
    spec = feature_spec(features)
    return stacked_pairs(spec, trace_list(trajectories, "trajectories"))


@dataclass(frozen=True)
class _Cap:
    cond_cap: int


@dataclass(frozen=True)
class _Seed:
    seed: int


@dataclass(frozen=True)
class ArraysSetup:
    """What a family reads of an experiment when its data are arrays in memory: the feature spec, the
    ``[federated]`` settings, the GP's conditioning cap; no recorded cars (no calibrated prior)."""

    features: FeatureSpec
    fed: FederatedConfig
    model: _Cap = _Cap(512)
    experiment: _Seed = field(default_factory=lambda: _Seed(0))
    prior: None = None
    calibrated_prior: bool = False


def _family(family: str, options: Mapping | None, setup: ArraysSetup):
    """The family ``family`` (a registry name) with ``options`` (its Options' keys) on ``setup``."""
    try:
        cls = registry.family(family)
    except registry.PluginError as exc:
        raise ArgumentError("family", str(exc)) from None
    if options is not None and not isinstance(options, Mapping):
        raise ArgumentError("options", f"must be a dict of the family's keys, got {type(options).__name__}")
    try:
        made = cls(cls.Options(**dict(options or {})), setup)
    except TypeError as exc:
        raise ArgumentError("options", f"{exc} (the keys of family {family!r}: its Options dataclass)") from None
    except ValueError as exc:
        raise ArgumentError("options", str(exc)) from None
    problem = made.problem()
    if problem is not None:
        raise ArgumentError("family", f"{family!r} cannot fit arrays here: {problem}")
    return made


def _client(vehicle: str, x, y, spec: FeatureSpec, family, settings: FederatedConfig, argument: str = "") -> VehicleClient:
    x, y = _pairs(argument, x, y, spec)
    try:
        template = family.template(vehicle, None, 0.0)
    except (AttributeError, TypeError) as exc:  # a family that fits on trajectories, not on arrays
        raise ArgumentError("family", f"{family.name!r} fits on a vehicle's trajectories, not on (x, y) arrays "
                                      f"({type(exc).__name__}: {exc}); train it with python -m federated train") from None
    return VehicleClient(vehicle, template, spec.standardize_x(x), spec.standardize_y(y), client_settings(settings), family)


def _gp_options(family: str, options: Mapping | None, mean: str) -> dict | None:
    """``mean`` (the GP's shorthand) merged into the GP family's options."""
    one_of("mean", mean, MEANS)
    if family != "gp":
        return None if options is None else dict(options)
    return {"mean": mean, **dict(options or {})}


def fit(x, y, features: str | FeatureSpec = "dynamic", *, family: str = "gp", options: Mapping | None = None,
        mean: str = "zero", settings: FederatedConfig | None = None, cond_cap: int = 512,
        vehicle: str = "vehicle") -> DriverModel:
    """One vehicle's driver model of ``family`` (a registered name, default the GP) fitted on its own raw
    x (n, d) and y (n,) (x may be (n,) for a one-input spec such as ``paper``).

    ``settings.rounds`` blocks of ``settings.local_steps`` steps of the family's training
    (``batch_size``, ``lr``, ``optimizer``; minibatch seeds from ``settings.seed`` and ``vehicle``),
    the schedule of the pipeline's ``local`` sharing. ``options``: the family's keys (its ``Options``);
    ``mean`` ("zero" or "linear") is the GP's. A GP conditions its predictions on at most
    ``cond_cap`` of the points.
    """
    settings = _settings(settings)
    spec = feature_spec(features)
    setup = ArraysSetup(spec, settings, _Cap(integer("cond_cap", cond_cap, 1)), _Seed(settings.seed))
    made = _family(family, _gp_options(family, options, mean), setup)
    return _client(vehicle, x, y, spec, made, settings).train_local(settings.rounds)


@dataclass(frozen=True)
class Federation:
    """What :func:`federate` returns: θ̂_S, the round history and every vehicle's models.

    ``federated[v]``: θ̂_S conditioned on v's own data; ``personalized[v]``: Eq. 8 from θ̂_S on
    v's own data (empty when ``personalize=False``).
    """

    params: dict[str, np.ndarray]
    history: list[RoundRecord]
    federated: dict[str, DriverModel]
    personalized: dict[str, DriverModel]


def federate(data: Mapping[str, tuple[np.ndarray, np.ndarray]], features: str | FeatureSpec = "dynamic", *,
             family: str = "gp", options: Mapping | None = None, strategy: str = "fedavg",
             strategy_options: Mapping | None = None, mean: str = "zero", settings: FederatedConfig | None = None,
             cond_cap: int = 512, personalize: bool = True, progress: bool = False) -> Federation:
    """Algorithm 1 in this process over ``{vehicle: (x, y)}`` (raw arrays; only parameters are shared).

    ``settings.rounds`` rounds of ``strategy`` (a registered name, default ``fedavg``; its keys in
    ``strategy_options``, e.g. FedProx's ``{"mu": 0.1}``) over ``family``'s models (default the GP,
    ``mean`` its prior mean; ``options`` the family's keys): each vehicle's ``settings.local_steps``
    local steps, then the strategy's aggregation (FedAvg: α_v = N_v/ΣN; private over the fleet with
    ``settings.dp``), with the fault rules of :func:`federated.federation.inprocess.run_inprocess`
    (``min_replies``); then each vehicle's federated model (θ̂ on its own data) and personalized one
    (Eq. 8 from θ̂, ω = ``settings.omega``), as ``make train`` builds them in-process.
    """
    settings = _settings(settings)
    if settings.runner != "inprocess":
        raise ArgumentError("settings.runner", f"federate runs in this process; runner {settings.runner!r} is the CLI's "
                                               "(python -m federated train --runner flower)")
    if not isinstance(data, Mapping):
        raise ArgumentError("data", f"must be a dict {{vehicle: (x, y)}}, got {type(data).__name__}")
    if not data:
        raise ArgumentError("data", "is empty: federate needs at least one vehicle")
    for vehicle, pair in data.items():
        if not isinstance(pair, (tuple, list)) or len(pair) != 2:
            raise ArgumentError(f"data[{vehicle!r}]", f"must be an (x, y) pair, got {type(pair).__name__}")
    if settings.min_replies > len(data):
        raise ArgumentError("settings.min_replies", f"{settings.min_replies} is more than the {len(data)} vehicle(s) of data")
    spec = feature_spec(features)
    setup = ArraysSetup(spec, settings, _Cap(integer("cond_cap", cond_cap, 1)), _Seed(settings.seed))
    made = _family(family, _gp_options(family, options, mean), setup)
    if strategy_options is not None and not isinstance(strategy_options, Mapping):
        raise ArgumentError("strategy_options", f"must be a dict of the strategy's keys, got {type(strategy_options).__name__}")
    try:
        method = registry.MethodSpec("federate", family, strategy, options=dict(strategy_options or {}))
        registry.options_of(registry.strategy(strategy), method)
    except registry.PluginError as exc:
        raise ArgumentError("strategy", str(exc)) from None
    except (TypeError, ValueError) as exc:
        raise ArgumentError("strategy_options", str(exc)) from None
    clients = [_client(v, x, y, spec, made, settings, f"data[{v!r}] ") for v, (x, y) in data.items()]
    template = clients[0].model
    result = run_inprocess(clients, template.get_shared(), make_strategy(template, settings, len(clients), method),
                           made.rounds(settings.rounds), round_timeout=settings.round_timeout or None,
                           progress=progress, desc="federate")
    return Federation(
        params=result.params, history=result.history,
        federated={c.vehicle: c.conditioned(result.params) for c in clients},
        personalized={c.vehicle: c.personalize(result.params) for c in clients} if personalize else {})


def rollout(model, trajectory) -> RolloutResult:
    """Open-loop rollout of a dynamic model along ``trajectory``'s leader (speed and acceleration),
    from its first recorded state (speed m/s, gap m, acceleration m/s²): the model's own speed and
    gap fed back each step (:func:`federated.model.evaluation.rollout.open_loop_rollout`), how ``make train``
    scores a dynamic model. ``trajectory``: one trace, as :func:`training_arrays` takes."""
    if not _model(model).features.dynamic:
        raise ArgumentError("model", f"preset {model.features.preset!r} does not predict acceleration: nothing to roll out "
                                     "(federated.speed_rmse scores it)")
    return scoring.rollout(model, trace_argument(trajectory, "trajectory"))


def speed_rmse(model, trajectory) -> float:
    """Speed RMSE (m/s) of the model on ``trajectory``: a dynamic model's open-loop rollout, a
    ``paper`` model's prediction at every leader speed (:func:`federated.model.evaluation.scoring.speed_rmse`)."""
    return scoring.speed_rmse(_model(model), trace_argument(trajectory, "trajectory"))


def controller(model) -> LearnedController:
    """The driver model as a ``sim`` controller (:class:`~federated.replay.learned_controller.LearnedController`):
    ``sim.Follower(name, federated.controller(model), initial_gap=...)`` drives it in SUMO (``sim.simulate``).

    A dynamic model commands v + â·dt each step, a ``paper`` model f(v_L at the step's end).
    It has no equilibrium gap, so a Follower it drives needs ``initial_gap`` (m).
    """
    return LearnedController(_model(model))


__all__ = ["MEANS", "Federation", "controller", "feature_spec", "federate", "fit", "rollout", "speed_rmse",
           "training_arrays"]
