"""The cars' calibrated Eq. 1-2 laws of a trained ``[recorded]`` experiment, read back from its metrics.json.

What ``python -m sim export-vtypes`` maps onto SUMO vTypes (:mod:`sim.recorded.vtypes`) and
what a network class ``calibrated = "<experiment>", car = "<car>"`` drives
(:mod:`sim.config.experiment`). metrics.json ``calibrated``: {car: {K, tau, delta, a_min,
a_max, actuator_lag, ...}} (SI units), as ``make train`` writes it. Each law is checked as a
config's ``[classes]`` entry is (:func:`sim.config.specs.parse_class`), an error naming the file and
``calibrated.<car>.<key>``.
"""
from __future__ import annotations

import json
from pathlib import Path

from sim.config.specs import ConfigError, ConfigReader, VehicleClass, parse_class

CALIBRATED_KEYS = ("K", "tau", "delta", "a_min", "a_max", "actuator_lag")


def classes_from_metrics(path: Path) -> dict[str, VehicleClass]:
    """Each car's calibrated class from a ``[recorded]`` experiment's metrics.json (``calibrated``)."""
    try:
        metrics = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: missing: train the experiment first (make train CONFIG=...)") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read ({exc})") from None
    calibrated = metrics.get("calibrated") if isinstance(metrics, dict) else None
    if not isinstance(calibrated, dict) or not calibrated:
        raise ConfigError(f"{path}: calibrated: missing (only a [recorded] experiment calibrates its cars)")
    reader = ConfigReader(Path(path))
    out = {}
    for car, c in calibrated.items():
        missing = [k for k in CALIBRATED_KEYS if not isinstance(c, dict) or k not in c]
        if missing:
            raise ConfigError(f"{path}: calibrated.{car}: missing {', '.join(missing)}")
        out[car] = parse_class(reader, car, {k: c[k] for k in CALIBRATED_KEYS}, prefix=f"calibrated.{car}")
    return out
