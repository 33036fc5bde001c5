"""When two speed RMSEs are too close to call: a tie, not a win.

Two speed RMSEs a and b (m/s) tie when |a − b| is below the resolution
max(:data:`RELATIVE`·min(a, b), :data:`ABSOLUTE`): 1 % of the smaller, or 1e-3 m/s, whichever
is larger. On the noise-free simulated experiments every good method reaches ~1e-4 m/s, where
which one is lowest moves with floating-point rounding; on recorded cars a difference of a
per cent is within what another seed of the same training moves. Every page that names a
best method or counts wins (the README's table, docs/results.md, report.md) takes it from
here and states :data:`RULE` once.
"""
from __future__ import annotations

from collections.abc import Mapping

RELATIVE = 0.01
ABSOLUTE = 1e-3  # m/s
RULE = ("speed RMSEs closer than 1 % of the smaller or 0.001 m/s, whichever is larger, are a tie: no method "
        "beats another by less")


def resolution(a: float, b: float) -> float:
    """The smallest difference (m/s) between speed RMSEs ``a`` and ``b`` that is not a tie."""
    return max(RELATIVE * min(abs(a), abs(b)), ABSOLUTE)


def tied(a: float, b: float) -> bool:
    """Whether ``a`` and ``b`` differ by less than their :func:`resolution`."""
    return abs(a - b) < resolution(a, b)


def beats(a: float, b: float) -> bool:
    """``a`` lower than ``b`` by at least the resolution."""
    return a < b and not tied(a, b)


def at_most(a: float, b: float) -> bool:
    """``a`` ≤ ``b`` or tied with it (not higher by the resolution or more)."""
    return not beats(b, a)


def best(scores: Mapping[str, float]) -> list[str]:
    """The methods tied with the lowest score (one when it wins), in the order of ``scores``."""
    if not scores:
        return []
    low = min(scores.values())
    return [m for m, x in scores.items() if not beats(low, x)]


def best_text(scores: Mapping[str, float], fmt=lambda x: f"{x:.3g}") -> str:
    """``\\`pooled\\` 0.88`` for a winner, ``tie: \\`local\\`, \\`pooled\\``` for several within the resolution, "—" for none."""
    names = best(scores)
    if not names:
        return "—"
    if len(names) == 1:
        return f"`{names[0]}` {fmt(scores[names[0]])}"
    return "tie: " + ", ".join(f"`{m}`" for m in names)
