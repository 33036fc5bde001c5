"""JSON records of results (metrics.json, replay.json): stable bytes for a seed.

Floats are kept to 6 significant digits, inf/nan become null (JSON has neither), numpy
scalars and arrays become plain numbers and lists, keys are sorted when dumped.
"""
from __future__ import annotations

import json
import math

import numpy as np


def rounded(value, digits: int = 6):
    """``value`` with every float to ``digits`` significant digits, recursively."""
    if isinstance(value, dict):
        return {str(k): rounded(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [rounded(v, digits) for v in value]
    if isinstance(value, np.ndarray):
        return rounded(value.tolist(), digits)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return float(f"{v:.{digits}g}") if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def record_text(record: dict) -> str:
    """The file text of a record: indented JSON, keys sorted, newline-terminated."""
    return json.dumps(record, indent=1, sort_keys=True) + "\n"
