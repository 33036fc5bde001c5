"""The known conditions of a recorded segment: the ACC headway (distance) setting its car drove.

Settings are ordered, :data:`SETTINGS` = ("short", "medium", "long"); a recording names them by
its own codes (:data:`CODES`: OpenACC's ``Distance_setting`` S / M / L). A setting that is not
known for a car is ``None`` (OpenACC's "mixed" tests: every car chose its own setting and the
file does not say which, see :func:`openacc_settings`).
"""
from __future__ import annotations

from collections.abc import Collection, Sequence

SETTINGS = ("short", "medium", "long")  # ordered: shorter headway first
CODES = {"S": "short", "M": "medium", "L": "long", "SHORT": "short", "MEDIUM": "medium", "LONG": "long"}


def setting_of(code: str | None) -> str | None:
    """The setting a code names (``"S"`` → ``"short"``, case-insensitive), None for an empty, "mixed" or unknown code."""
    if code is None:
        return None
    return CODES.get(code.strip().upper())


def agreed(stated: Collection[str]) -> str | None:
    """The setting of a recording whose rows state ``stated``: the one they all state, None when they state
    none or several (a "mixed" recording, as OpenACC's mixed tests)."""
    distinct = set(stated)
    return next(iter(distinct)) if len(distinct) == 1 else None


def rank(setting: str) -> int:
    """The position of a setting in :data:`SETTINGS` (short = 0)."""
    return SETTINGS.index(setting)


def openacc_settings(stem: str, codes: Sequence[str], followers: Sequence[str]) -> dict[str, str | None]:
    """car → its setting in one OpenACC file, from the ``Distance_setting`` row (``codes``, its cells).

    One code per vehicle of ``Vehicle_order`` (``followers`` here is that whole order): each car
    its own. A single code: the setting of the whole platoon, except in a file the publisher
    names ``mixed_...`` (the "mixed" tests, where the cars' settings differ): there the single
    code cannot be every car's (the published mixed files say ``S``), so every car's setting is
    unknown (None). A "mixed" or unreadable code is unknown too.
    """
    cars = list(followers)
    if len(codes) == len(cars) and len(codes) > 1:
        return {car: setting_of(c) for car, c in zip(cars, codes)}
    if len(codes) != 1 or stem.lower().startswith("mixed"):
        return {car: None for car in cars}
    return {car: setting_of(codes[0]) for car in cars}
