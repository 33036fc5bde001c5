"""How every figure draws a method: a colour and a line style, from its spec.

The colour says the family and the role (:class:`federated.report.roles.Role`): for the
built-in families the colours the figures have always had (:data:`PALETTE`: the GP red /
cyan / blue / green for local / pooled / federated / personalized, the law orange / purple /
brown). A method's *variants* (the same family and role, other options: ``local_mean`` beside
``local``) keep its colour and change the line: the first in table order solid (or its
palette's line), the next dotted for a baseline (local, pooled: drawn wide underneath) and
dashed for a sharing method, then the others of :data:`VARIANT_LINES`. Any other family (a
user's) gets a colour of its own (:data:`FAMILY_COLOURS`, picked by a checksum of the family's
name, so the same in every process) and a line per role (:data:`ROLE_LINES`); its variants
take the next colours. A method no table holds is drawn in :data:`NEUTRAL`.
"""
from __future__ import annotations

import zlib
from typing import NamedTuple

from federated.report.roles import ReportMethods, Role


class Style(NamedTuple):
    """A matplotlib colour and line style."""

    colour: str
    linestyle: str


NEUTRAL = Style("tab:gray", "-")
#: (family, role) → the style of its first method, for the built-in families
PALETTE: dict[tuple[str, Role], Style] = {
    ("gp", Role.LOCAL): Style("tab:red", "-"), ("gp", Role.POOLED): Style("tab:cyan", "-"),
    ("gp", Role.FEDERATED): Style("tab:blue", "-"), ("gp", Role.PERSONALIZED): Style("tab:green", "-"),
    ("law", Role.LOCAL): Style("tab:orange", "-"), ("law", Role.FEDERATED): Style("tab:purple", "-."),
    ("law", Role.PERSONALIZED): Style("tab:brown", "-."),
    ("setting_law", Role.PERSONALIZED): Style("tab:pink", "-"), ("setting_gp", Role.PERSONALIZED): Style("tab:olive", "-"),
}
#: the lines of a method's variants after its first: a baseline's, then a sharing method's
VARIANT_LINES = {"baseline": (":", "--", "-."), "sharing": ("--", ":", "-.")}
#: the colours of a family without a palette (none of them in it)
FAMILY_COLOURS = ("goldenrod", "teal", "indigo", "crimson", "darkkhaki", "slateblue", "saddlebrown", "darkcyan")
#: the line of each role of a family without a palette
ROLE_LINES = {Role.LOCAL: ":", Role.POOLED: "-.", Role.FEDERATED: "--", Role.PERSONALIZED: "-"}


def style(name: str, methods: ReportMethods) -> Style:
    """The colour and line style of method ``name`` in every figure (module docstring)."""
    spec = methods.spec(name)
    if spec is None:
        return NEUTRAL
    role = methods.role(name)
    siblings = [m for m in methods.specs if methods.family(m) == spec.family and methods.role(m) is role]
    variant = siblings.index(name)
    first = PALETTE.get((spec.family, role))
    if first is None:
        start = zlib.crc32(spec.family.encode())
        return Style(FAMILY_COLOURS[(start + variant) % len(FAMILY_COLOURS)], ROLE_LINES[role])
    if variant == 0:
        return first
    lines = VARIANT_LINES["baseline" if role in (Role.LOCAL, Role.POOLED) else "sharing"]
    return Style(first.colour, lines[(variant - 1) % len(lines)])


def baseline_drawn_wide(name: str, methods: ReportMethods) -> bool:
    """Whether a prediction figure draws ``name`` wide and light underneath the others (a method that does
    not share: local or pooled), so that where they overlap both stay visible."""
    return methods.role(name) in (Role.LOCAL, Role.POOLED)
