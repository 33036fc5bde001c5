"""The plug-in doors: model families, federated strategies, personalizations, and the method table.

A *method* — one column of every results table, one folder of ``models/`` — is a model
**family** (what a vehicle's driver model is and how it trains), a **sharing** (``local``:
the vehicle's own data only; ``pooled``: one model on every vehicle's raw data, the baseline
federated learning argues against; or a federated **strategy**, e.g. ``fedavg``) and a
**personalization** applied to the strategy's global parameters on each vehicle (``none`` or
e.g. ``eq8``, the paper's Eq. 8). The paper's ``personalized`` is ``gp × fedavg × eq8``.

Each registry maps a name to its object, or to ``"module:attribute"`` loaded on first use
(so naming a family costs no import): built-ins are listed below, a user's module adds its own
with :func:`register_family`, :func:`register_strategy`, :func:`register_personalization` and
:func:`register_method`, and a config loads such modules with ``[plugins] modules = [...]``
(:func:`load_plugins`, run before the config is validated, also on every Flower node).
docs/extending.md shows a complete family and a complete strategy written outside the package.

A method's ``options`` are the keys of its family, strategy and personalization (each
declares them as a frozen dataclass ``Options`` with defaults); a config may set them in a
``[methods.<name>]`` table, or define a new method there
(``family = ..., sharing = ..., personalization = ...`` plus options).

This module is the bottom of ``federated``: it imports nothing of the package, only resolves
names.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

LOCAL = "local"  # sharing: each vehicle on its own data, the federation's schedule
POOLED = "pooled"  # sharing: one model on every vehicle's raw data
NONE = "none"  # personalization: the strategy's global parameters, conditioned on the vehicle's data
SHARINGS_WITHOUT_STRATEGY = (LOCAL, POOLED)


class PluginError(ValueError):
    """A name no registry holds, a plug-in module that does not import, or a bad registration."""


@dataclass(frozen=True)
class MethodSpec:
    """One method: ``family`` × ``sharing`` × ``personalization`` (registry names) and its options.

    ``options``: the method's values of its family's, strategy's and personalization's keys
    (those not given take the plug-in's default). ``note``: one line for the docs and reports.
    """

    name: str
    family: str
    sharing: str
    personalization: str = NONE
    options: Mapping[str, Any] = field(default_factory=dict)
    note: str = ""

    @property
    def federated(self) -> bool:
        """Whether the method trains through a federated strategy (not local, not pooled)."""
        return self.sharing not in SHARINGS_WITHOUT_STRATEGY

    @property
    def federation(self) -> tuple:
        """What identifies the federation run the method reads (methods sharing it share one run):
        family, sharing and the options, the personalization's excluded."""
        own = personalization(self.personalization).Options if self.personalization != NONE else None
        skip = {f.name for f in fields(own)} if own is not None else set()
        if own is not None and self.federated:  # a key the strategy also reads (Per-FedAvg's alpha) names the run
            skip -= {f.name for f in fields(strategy(self.sharing).Options)}
        return (self.family, self.sharing, tuple(sorted((k, v) for k, v in self.options.items() if k not in skip)))

    def record(self) -> dict:
        """The method as plain values (metrics.json, the model hash)."""
        return {"family": self.family, "sharing": self.sharing, "personalization": self.personalization,
                "options": dict(sorted(self.options.items()))}


# -- the built-in registries ---------------------------------------------------------------------

_FAMILIES: dict[str, Any] = {
    "gp": "federated.model.families.gp:GPFamily",
    "law": "federated.model.families.law:LawFamily",
    "setting_law": "federated.model.families.setting:SettingLawFamily",
    "setting_gp": "federated.model.families.setting:SettingGPFamily",
    "idm": "federated.model.families.idm:IDMFamily",
}
_STRATEGIES: dict[str, Any] = {
    "fedavg": "federated.federation.strategies.fedavg:FedAvg",
    "fedprox": "federated.federation.strategies.fedprox:FedProx",
    "fedavgm": "federated.federation.strategies.fedavgm:FedAvgM",
    "fedadam": "federated.federation.strategies.fedadam:FedAdam",
    "fedyogi": "federated.federation.strategies.fedyogi:FedYogi",
    "ditto": "federated.federation.strategies.ditto:Ditto",
    "pfedme": "federated.federation.strategies.pfedme:PFedMe",
    "perfedavg": "federated.federation.strategies.perfedavg:PerFedAvg",
    "apfl": "federated.federation.strategies.apfl:APFL",
    "ifca": "federated.federation.strategies.ifca:IFCA",
}
_PERSONALIZATIONS: dict[str, Any] = {
    "eq8": "federated.federation.strategies.eq8:Eq8",
    "personal": "federated.federation.strategies.personal:Personal",
    "adapt": "federated.federation.strategies.adapt:Adapt",
    "mix": "federated.federation.strategies.mix:Mix",
    "cluster": "federated.federation.strategies.cluster:Cluster",
}
#: model-file kind → the family that reads it (``federated.model.driver_model.load_model``)
_KINDS: dict[str, str] = {"gp": "gp", "gp_physics": "gp", "linear_acc": "law", "linear_acc_setting": "setting_law",
                          "gp_physics_setting": "setting_gp", "idm": "idm", "gp_mixture": "gp"}

_GP_MEAN = {"mean": "linear"}
#: The built-in methods, in the order tables, figures and replay.json list them.
_METHODS: dict[str, MethodSpec] = {m.name: m for m in (
    MethodSpec("calibrated", "law", LOCAL, note="the car's Eq. 1-2 law fitted on its own training files"),
    MethodSpec("federated_calibrated", "law", "fedavg", note="FedAvg of the cars' law parameters"),
    MethodSpec("personalized_calibrated", "law", "fedavg", "eq8", {"omega": "folds"},
               note="each car's law refitted toward the fleet's, omega chosen on training folds"),
    MethodSpec("calibrated_setting", "setting_law", "fedavg", "eq8",
               note="the law per ACC headway setting, the fleet's scale for a setting the car never drove"),
    MethodSpec("personalized_setting", "setting_gp", "fedavg", "eq8",
               note="personalized's GP on the residual of the law per setting"),
    MethodSpec("local", "gp", LOCAL, note="Algorithm 2 on the vehicle's own data"),
    MethodSpec("local_mean", "gp", LOCAL, options=_GP_MEAN, note="local with the GP's linear prior mean"),
    MethodSpec("pooled", "gp", POOLED, note="one GP on every vehicle's raw data"),
    MethodSpec("pooled_mean", "gp", POOLED, options=_GP_MEAN, note="pooled with the linear prior mean"),
    MethodSpec("federated", "gp", "fedavg", note="Algorithm 1: FedAvg of the GP's log-hyperparameters"),
    MethodSpec("federated_mean", "gp", "fedavg", options=_GP_MEAN, note="federated, the linear mean's weights shared too"),
    MethodSpec("personalized", "gp", "fedavg", "eq8", note="Eq. 8 from federated's parameters on own data"),
    MethodSpec("personalized_mean", "gp", "fedavg", "eq8", options=_GP_MEAN, note="Eq. 8 from federated_mean"),
    MethodSpec("idm", "idm", LOCAL, note="the car's IDM fitted on its own training files"),
    MethodSpec("federated_idm", "idm", "fedavg", note="FedAvg of the cars' IDM parameters"),
    MethodSpec("personalized_idm", "idm", "fedavg", "eq8", {"omega": "folds"},
               note="each car's IDM refitted toward the fleet's, omega chosen on training folds"),
    MethodSpec("fedprox", "gp", "fedprox", note="FedProx: local steps with (mu/2)·|theta − theta_t|²"),
    MethodSpec("fedprox_mean", "gp", "fedprox", options=_GP_MEAN, note="fedprox with the linear prior mean"),
    *(spec for name, sharing, personalization, note in (
        ("fedavgm", "fedavgm", NONE, "FedAvgM: FedAvg with server momentum"),
        ("fedadam", "fedadam", NONE, "FedAdam: the server's Adam step on FedAvg's pseudo-gradient"),
        ("fedyogi", "fedyogi", NONE, "FedYogi: FedAdam with Yogi's second moment"),
        ("ditto", "ditto", "personal", "Ditto: a personal model pulled toward the global one by (lam/2)·|v − theta|²"),
        ("pfedme", "pfedme", "personal", "pFedMe: Moreau-envelope personal models, the server mixing by beta"),
        ("perfedavg", "perfedavg", "adapt", "Per-FedAvg: a global model that adapts in one local step"),
        ("apfl", "apfl", "mix", "APFL: a learned mix (alpha) of personal and global predictive means"),
        ("ifca", "ifca", "cluster", "IFCA: k cluster models, each vehicle the one of lowest loss"),
    ) for spec in (MethodSpec(name, "gp", sharing, personalization, note=note),
                   MethodSpec(f"{name}_mean", "gp", sharing, personalization, _GP_MEAN, f"{name} with the linear prior mean"))),
)}
#: The personalized-FL baselines (each a method and its ``_mean``): their strategies' key hyperparameters are chosen
#: on training folds (``[baselines]``, :mod:`federated.pipelines.tuning`)
PFL_METHODS = ("fedprox", "fedavgm", "fedadam", "fedyogi", "ditto", "pfedme", "perfedavg", "apfl", "ifca")
#: Every baseline method: each of :data:`PFL_METHODS` and its ``_mean`` (the results page compares them in a section
#: of their own, not in the README's compact table)
BASELINE_METHODS = tuple(name for base in PFL_METHODS for name in (base, f"{base}_mean"))
#: What a recorded experiment always trains beside ``[model] methods``: the car's own calibrated law, whose
#: model is also the GP's prior mean under ``[model] prior = "calibrated"`` (a method name)
RECORDED_BASELINE = "calibrated"
#: ``[model]`` flags of a recorded experiment that add methods: the fleet law, the law per headway setting
FLAG_METHODS = {"fleet_law": ("federated_calibrated", "personalized_calibrated"),
                "setting_law": ("calibrated_setting", "personalized_setting")}
#: The methods ``[model] methods`` trains when it is not given (the paper's GP, both means).
DEFAULT_METHODS = ("local", "pooled", "federated", "personalized", "local_mean", "pooled_mean", "federated_mean",
                   "personalized_mean")
_LOADED: dict[tuple[str, str], Any] = {}


def _resolve(table: dict[str, Any], what: str, name: str):
    if name not in table:
        raise PluginError(f"unknown {what} {name!r} (known: {', '.join(sorted(table))})")
    key = (what, name)
    if key not in _LOADED:
        target = table[name]
        if isinstance(target, str):
            module, _, attr = target.partition(":")
            target = getattr(importlib.import_module(module), attr)
        _LOADED[key] = target
    return _LOADED[key]


def family(name: str):
    """The family class registered as ``name`` (:class:`federated.model.families.protocol.Family`)."""
    return _resolve(_FAMILIES, "family", name)


def strategy(name: str):
    """The strategy class registered as ``name`` (:class:`federated.federation.strategy.Strategy`)."""
    return _resolve(_STRATEGIES, "strategy", name)


def personalization(name: str):
    """The personalization class registered as ``name`` (:class:`federated.federation.strategy.Personalization`)."""
    return _resolve(_PERSONALIZATIONS, "personalization", name)


def family_of_kind(kind: str):
    """The family class whose model files have ``kind``."""
    if kind not in _KINDS:
        raise PluginError(f"unknown model kind {kind!r}; known: {sorted(_KINDS)}")
    return family(_KINDS[kind])


def method(name: str) -> MethodSpec:
    if name not in _METHODS:
        raise PluginError(f"unknown method {name!r} (known: {', '.join(_METHODS)})")
    return _METHODS[name]


def methods() -> dict[str, MethodSpec]:
    """Every registered method, in table order (built-ins first, then a user's in registration order)."""
    return dict(_METHODS)


def names(kind: str) -> tuple[str, ...]:
    """The registered names of ``kind`` ("family" | "strategy" | "personalization" | "kind")."""
    return tuple({"family": _FAMILIES, "strategy": _STRATEGIES, "personalization": _PERSONALIZATIONS,
                  "kind": _KINDS}[kind])


def ordered(names_) -> list[str]:
    """``names_`` in the method table's order, unregistered ones after it, sorted."""
    names_ = list(names_)
    return [m for m in _METHODS if m in names_] + sorted(m for m in names_ if m not in _METHODS)


# -- registration --------------------------------------------------------------------------------

def _register(table: dict, what: str, name: str, obj) -> None:
    if not isinstance(name, str) or not name.isidentifier():
        raise PluginError(f"a {what} name must be an identifier, got {name!r}")
    if name in table and table[name] is not obj and _LOADED.get((what, name)) is not obj:
        raise PluginError(f"{what} {name!r} is registered already")
    table[name] = obj
    _LOADED[(what, name)] = obj


def register_family(name: str, cls, kinds: tuple[str, ...] = ()) -> None:
    """Make ``cls`` (a :class:`~federated.model.families.protocol.Family`) the family ``name``; ``kinds``:
    the ``kind`` strings of its model files (default ``(name,)``)."""
    _register(_FAMILIES, "family", name, cls)
    for kind in kinds or (name,):
        if _KINDS.get(kind, name) != name:
            raise PluginError(f"model kind {kind!r} belongs to family {_KINDS[kind]!r} already")
        _KINDS[kind] = name


def register_strategy(name: str, cls) -> None:
    """Make ``cls`` (a :class:`~federated.federation.strategy.Strategy`) the strategy ``name``."""
    if name in SHARINGS_WITHOUT_STRATEGY:
        raise PluginError(f"{name!r} is a sharing of its own, not a strategy name")
    _register(_STRATEGIES, "strategy", name, cls)


def register_personalization(name: str, cls) -> None:
    """Make ``cls`` (a :class:`~federated.federation.strategy.Personalization`) the personalization ``name``."""
    if name == NONE:
        raise PluginError(f"{NONE!r} means no personalization")
    _register(_PERSONALIZATIONS, "personalization", name, cls)


def register_method(name: str, family: str, sharing: str, personalization: str = NONE,
                    options: Mapping[str, Any] | None = None, note: str = "") -> MethodSpec:
    """Add the method ``name`` (family × sharing × personalization, registry names) to the table."""
    if not isinstance(name, str) or not name.isidentifier():
        raise PluginError(f"a method name must be an identifier, got {name!r}")
    spec = MethodSpec(name, family, sharing, personalization, dict(options or {}), note)
    if name in _METHODS and _METHODS[name] != spec:
        raise PluginError(f"method {name!r} is registered already (as {_METHODS[name].record()})")
    _METHODS[name] = spec
    return spec


def options_of(cls, spec: MethodSpec):
    """``cls.Options`` (a family's, strategy's or personalization's) from the options of ``spec`` that name its
    fields (ValueError from the Options' own checks, naming the key)."""
    own = {f.name for f in fields(cls.Options)}
    return cls.Options(**{k: v for k, v in spec.options.items() if k in own})


FOLDS = "folds"  # a strategy option's value asking for it to be chosen on training folds (federated.pipelines.tuning)


def folds_keys(spec: MethodSpec) -> list[str]:
    """The options of ``spec``'s strategy that ``spec`` sets to ``"folds"`` (chosen on training folds)."""
    if not spec.federated:
        return []
    return [f.name for f in fields(strategy(spec.sharing).Options) if spec.options.get(f.name) == FOLDS]


def folds_grid(spec: MethodSpec, key: str, vehicles: int | None = None) -> tuple:
    """The stated grid ``key`` of ``spec`` is chosen from: its strategy's ``grid`` (a fleet's k at most its
    ``vehicles``); empty when the strategy states none."""
    values = tuple(getattr(strategy(spec.sharing), "grid", {}).get(key, ()))
    if key == "k" and vehicles is not None:
        values = tuple(v for v in values if v <= vehicles)
    return values


def with_options(spec: MethodSpec, **options) -> MethodSpec:
    """``spec`` with ``options`` set over its own."""
    return replace(spec, options={**spec.options, **options})


def load_plugins(modules, base: Path | None = None) -> list[str]:
    """Import the user modules named in ``[plugins] modules`` (dotted names, or ``.py`` paths relative to
    ``base``, the config's folder, which is also put on ``sys.path``); they register their plug-ins.
    :class:`PluginError` names the module that does not import and why."""
    loaded = []
    if base is not None and str(base) not in sys.path:
        sys.path.insert(0, str(base))
    for entry in modules:
        name = entry
        try:
            if entry.endswith(".py"):
                path = (base / entry) if base is not None else Path(entry)
                name = path.stem
                if name not in sys.modules:
                    spec = importlib.util.spec_from_file_location(name, path)
                    if spec is None or spec.loader is None:
                        raise ImportError(f"no Python file at {path}")
                    module = importlib.util.module_from_spec(spec)
                    sys.modules[name] = module
                    try:
                        spec.loader.exec_module(module)
                    except BaseException:
                        del sys.modules[name]
                        raise
            else:
                importlib.import_module(entry)
        except PluginError:
            raise
        except Exception as exc:  # any error of a user's module: one line naming it
            raise PluginError(f"plug-in module {entry!r} does not import: {type(exc).__name__}: {exc}") from None
        loaded.append(name)
    return loaded


__all__ = ["BASELINE_METHODS", "DEFAULT_METHODS", "FLAG_METHODS", "LOCAL", "PFL_METHODS", "FOLDS", "folds_grid", "folds_keys", "RECORDED_BASELINE", "NONE", "POOLED", "MethodSpec", "PluginError", "family", "family_of_kind",
           "load_plugins", "method", "methods", "names", "options_of", "ordered", "personalization", "register_family",
           "register_method", "register_personalization", "register_strategy", "strategy", "with_options"]
