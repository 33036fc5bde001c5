"""SUMO testbed: leader profiles, linear-ACC followers (Eq. 1-2), per-vehicle datasets.

Library API (docs/library.md; loaded on first use, so ``import sim`` starts no SUMO and
imports no SciPy):

- configs: ``load_config(path)``, ``parse_config(text_or_dict, name=, base_dir=)``,
  ``ExperimentConfig``, ``VehicleClass``, ``ConfigError`` (``sim.config.experiment``);
- simulation: ``run_scenario(config, vehicle, scenario) -> Trajectory`` (one pair in memory,
  the numbers ``python -m sim generate`` writes; ``sim.api``), ``simulate``, ``Follower``,
  ``SimulationError`` (``sim.sumo.engine``), ``Trajectory`` (``sim.sumo.trajectory``: what every SUMO
  run returns), ``LinearACC`` (``sim.sumo.controllers``),
  ``leader_speeds`` (``sim.sumo.profiles``), ``pair_seed`` (``sim.datasets.pairs``);
- traces: ``Trace`` (one follower behind one leader, the dataset columns: what a dataset file,
  a recorded stretch and a calibration track all are), ``as_trace`` (``sim.datasets.trace``);
- calibration of Eq. 1-2 by open-loop rollouts: ``calibrate(tracks, step_length, ...)``,
  ``Calibration`` (``sim.recorded.calibration``);
- errors: ``ArgumentError`` (``sim.config.arguments``: a ValueError naming the bad argument of a
  library call, in the words of the config key it matches).

Internal contracts: docs/ARCHITECTURE.md (``sim.datasets.recorder``, ``python -m sim generate
CONFIG...``). ``sim`` never imports ``federated``.
"""
from __future__ import annotations

_PUBLIC = {
    "config": ("load_config", "parse_config", "ExperimentConfig", "VehicleClass", "ConfigError"),
    "arguments": ("ArgumentError",),
    "api": ("run_scenario",),
    "engine": ("simulate", "Follower", "SimulationError"),
    "trajectory": ("Trajectory",),
    "controllers": ("LinearACC",),
    "profiles": ("leader_speeds",),
    "pairs": ("pair_seed",),
    "trace": ("Trace", "as_trace"),
    "calibration": ("calibrate", "Calibration"),
}
__all__ = [name for names in _PUBLIC.values() for name in names]


def __getattr__(name: str):
    """A public name of :data:`_PUBLIC`, imported from its module on first use."""
    module = next((m for m, names in _PUBLIC.items() if name in names), None)
    if module == "config":
        from sim.config import experiment as source
    elif module == "arguments":
        from sim.config import arguments as source
    elif module == "api":
        from sim import api as source
    elif module == "engine":
        from sim.sumo import engine as source
    elif module == "trajectory":
        from sim.sumo import trajectory as source
    elif module == "controllers":
        from sim.sumo import controllers as source
    elif module == "profiles":
        from sim.sumo import profiles as source
    elif module == "pairs":
        from sim.datasets import pairs as source
    elif module == "trace":
        from sim.datasets import trace as source
    elif module == "calibration":
        from sim.recorded import calibration as source
    else:
        raise AttributeError(f"module 'sim' has no attribute {name!r}")
    value = getattr(source, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
