"""The config tables the rooms above ``sim.config`` parse, by name: the config reader has no import of them.

:func:`sim.config.experiment.load_config` reads the keys every experiment shares (``seed``,
``step_length``, ``profiles``, ``classes``, ``vehicles``, ``test``) itself. A table that belongs
to one room is parsed by that room's function, named here as ``"module:function"`` and
imported on first use (as ``federated.registry`` names its plug-ins), so that ``sim.config``
sits at the bottom of ``sim`` and the rooms point down at it (``tests/test_architecture.py``):

- ``[recorded]`` (``sim.recorded.spec``): an experiment on recorded files; its datasets are
  imported, not simulated (``sim.recorded.importer``);
- ``[network]`` (``sim.traffic.spec``): an experiment on a SUMO network; its datasets are its
  AVs' stretches behind their leaders (``sim.traffic.datasets``);
- ``[fleet]``, ``[platoons]`` (``sim.datasets.fleet``): vehicles drawn from distributions,
  followers behind one leader;
- ``model = "sumo"`` of a ``[classes]`` entry (``sim.sumo.native``): a class SUMO steps itself.

Each parser raises :class:`~sim.config.specs.ConfigError` naming the file and the dotted key.
"""
from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Table:
    """One table's parser and, for a table that makes an experiment of its own kind (its datasets come from
    somewhere else than leader profiles), the writer of those datasets: ``"module:function"`` strings."""

    parse: str
    datasets: str | None = None


#: ``[recorded]``: ``parse(reader, raw config, step_length) -> RecordedSpec``; ``datasets(cfg, out_root) -> folder``
#: ``[network]``: ``parse(reader, table, classes, step_length) -> NetworkSpec``; ``datasets`` as ``[recorded]``'s
#: ``[fleet]``: ``parse(reader, table, profiles, classes, vehicles, step_length, test) -> FleetInfo`` (fills the dicts)
#: ``[platoons]``: ``parse(reader, table, vehicles, classes) -> {name: followers}``
TABLES: dict[str, Table] = {
    "recorded": Table("sim.recorded.spec:parse_recorded", datasets="sim.recorded.importer:write_recorded"),
    "network": Table("sim.traffic.spec:parse_network", datasets="sim.traffic.datasets:write_network"),
    "fleet": Table("sim.datasets.fleet:expand_fleet"),
    "platoons": Table("sim.datasets.fleet:parse_platoons"),
}
#: ``[classes.<name>] model = ...`` other than the default ``linear_acc``: ``parse(reader, name, raw, prefix) -> class``
CLASS_MODELS: dict[str, str] = {"sumo": "sim.sumo.native:parse_native_class"}
#: The tables that make an experiment of their own kind, in the order they are looked for
KIND_TABLES = tuple(name for name, table in TABLES.items() if table.datasets is not None)


def resolve(target: str) -> Callable[..., Any]:
    """The function a ``"module:function"`` string names, imported."""
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def table_parser(name: str) -> Callable[..., Any]:
    """The parser of the top-level table ``name`` (a key of :data:`TABLES`)."""
    return resolve(TABLES[name].parse)


def class_parser(model: str) -> Callable[..., Any]:
    """The parser of a ``[classes]`` entry with ``model = <model>`` (a key of :data:`CLASS_MODELS`)."""
    return resolve(CLASS_MODELS[model])


def kind_of(config) -> str | None:
    """The kind table of an :class:`~sim.config.experiment.ExperimentConfig` (``"recorded"``, ``"network"``), or
    None for an experiment simulated behind its leader profiles."""
    return next((name for name in KIND_TABLES if getattr(config, name, None) is not None), None)


def datasets_writer(config) -> Callable[..., Any] | None:
    """``write(cfg, out_root) -> folder`` of the experiment's kind (None: its pairs are simulated, sim.datasets)."""
    kind = kind_of(config)
    return None if kind is None else resolve(TABLES[kind].datasets)
