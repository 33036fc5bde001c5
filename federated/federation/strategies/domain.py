"""The domain checks of a strategy's or personalization's options: one ``ValueError`` naming the key, in the words
of the ``[methods.<name>]`` table (``federated.config`` turns it into the ``error:`` line naming that key)."""
from __future__ import annotations

import math

from federated.registry import FOLDS


def number(key: str, value, low: float = -math.inf, high: float = math.inf, *, above: bool = False,
           below: bool = False, folds: bool = False) -> None:
    """ValueError unless ``value`` is a finite number in [low, high] (``above``: > low; ``below``: < high), or with
    ``folds`` the string ``"folds"``."""
    if folds and value == FOLDS:
        return
    ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
    ok = ok and (value > low if above else value >= low) and (value < high if below else value <= high)
    if not ok:
        lo = f"> {low:g}" if above else f">= {low:g}"
        hi = f"< {high:g}" if below else f"<= {high:g}"
        where = " and ".join(part for part, bound in ((lo, low), (hi, high)) if math.isfinite(bound))
        raise ValueError(f"{key}: must be a finite number {where}" + (f' or "{FOLDS}"' if folds else "")
                         + f", got {value!r}")


def integer(key: str, value, low: int = 1, folds: bool = False) -> None:
    """ValueError unless ``value`` is an integer >= ``low`` (or with ``folds`` the string ``"folds"``)."""
    if folds and value == FOLDS:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{key}: must be an integer >= {low}" + (f' or "{FOLDS}"' if folds else "") + f", got {value!r}")


def private_problem(cls, setup) -> str | None:
    """Why a strategy whose rounds are not FedAvg's aggregation cannot run under ``[federated] dp`` (DP-FedAvg
    clips and noises FedAvg's mean; it would drop the strategy's own server step)."""
    if getattr(getattr(setup, "fed", None), "dp", None) is not None:
        return (f"{cls.name} aggregates otherwise than FedAvg, and [federated] dp privatises FedAvg's mean only: "
                "drop [federated] dp or the method")
    return None
