"""JSON records of results (metrics.json, replay.json): stable bytes for a seed.

Floats are kept to 6 significant digits, inf/nan become null (JSON has neither), numpy
scalars and arrays become plain numbers and lists, keys are sorted when dumped.

A string-stability platoon that never completed is recorded as ``{"not_run": reason}``
(:func:`not_run`), with no verdict; the replay and the reports read verdicts through
:func:`verdict` and :func:`agreement`, so such a platoon is neither stable nor unstable and
counts in no tally.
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


def not_run(reason: str) -> dict:
    """The replay.json entry of a platoon that never completed (SUMO refused it, or it stopped on an error)."""
    return {"not_run": reason}


def verdict(entry: dict | None) -> bool | None:
    """The ``string_stable`` verdict of a platoon entry; None when it did not run, or there is none."""
    return None if not entry or "not_run" in entry else entry.get("string_stable")


def agreement(a: dict | None, b: dict | None) -> bool | None:
    """Whether two platoon entries give the same verdict; None unless both have one."""
    va, vb = verdict(a), verdict(b)
    return None if va is None or vb is None else va == vb
