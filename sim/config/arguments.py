"""One argument's value checked: the words a config key and a library argument share.

A settings dataclass (``federated.config.FederatedConfig`` & co.) checks its fields with these
in ``__post_init__`` and a library function (``sim.calibrate``, ``federated.fit``) its arguments,
raising :class:`ArgumentError` naming the argument; a config reader that builds the dataclass
turns it into its ``file: table.argument: problem`` line, so a file and a call get the same words.
"""
from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any


class ArgumentError(ValueError):
    """A library function or a settings dataclass was given a bad argument.

    ``argument`` names it (dotted within a nested one, e.g. ``dp.clip``; indexed for an item,
    e.g. ``tracks[2]``), ``problem`` says what is wrong; the message is ``argument: problem``.
    """

    def __init__(self, argument: str, problem: str):
        super().__init__(f"{argument}: {problem}")
        self.argument = argument
        self.problem = problem


def integer(argument: str, value: Any, lo: int) -> int:
    """``value`` as an int (numpy's too; not a bool), at least ``lo``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
        raise ArgumentError(argument, f"must be an integer >= {lo}, got {value!r}")
    return int(value)


def number(argument: str, value: Any, lo: float, strict: bool) -> float:
    """``value`` as a finite float (not a bool), above ``lo`` (``strict``) or at least it."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ArgumentError(argument, f"must be a finite number, got {value!r}")
    if value < lo or (strict and value == lo):
        raise ArgumentError(argument, f"must be {'>' if strict else '>='} {lo:g}, got {value!r}")
    return float(value)


def one_of(argument: str, value: Any, allowed: Sequence[str]) -> str:
    """``value``, a string of ``allowed``."""
    if not isinstance(value, str) or value not in allowed:
        raise ArgumentError(argument, f"must be one of {', '.join(allowed)}, got {value!r}")
    return value


def flag(argument: str, value: Any) -> bool:
    """``value``, a bool."""
    if not isinstance(value, bool):
        raise ArgumentError(argument, f"must be true or false, got {value!r}")
    return value
