"""How every report table writes the parameters of an Eq. 1-2 law, and where a fit left them on a bound.

One rounding per parameter, the same in every table (:func:`law_value`): k_s to 4 decimals
(1/s²), k_v to 3 (1/s), k_a, τ* (s), δ* (m) and τ_a (s) to 2. A fit that ends on a bound of
its box (:data:`sim.recorded.calibration.LOWER` / ``UPPER``) stores numbers such as
δ* = 1.7e-52 m, which print as the bound they are (``0.00``) and carry :data:`MARK`.
metrics.json ``calibration_bounds`` (:func:`federated.pipelines.recorded.bounds_record`) says
which parameters of which fit are on a bound, and the speeds of each car's training data.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

#: decimals of each parameter of θ = (k_s, k_v, k_a, τ*, δ*, τ_a)
DECIMALS = {"k_s": 4, "k_v": 3, "k_a": 2, "tau": 2, "delta": 2, "actuator_lag": 2}
#: the parameters as the report writes them
SYMBOLS = {"k_s": "k_s", "k_v": "k_v", "k_a": "k_a", "tau": "τ*", "delta": "δ*", "actuator_lag": "τ_a"}
UNITS = {"k_s": "1/s²", "k_v": "1/s", "k_a": "", "tau": "s", "delta": "m", "actuator_lag": "s"}
#: after a value that lies on a bound of its fit
MARK = "†"
GAINS = ("k_s", "k_v", "k_a")


def law_value(name: str, value: float, on_bound: Mapping[str, str] | None = None) -> str:
    """``value`` of parameter ``name`` rounded to its :data:`DECIMALS` (never "-0.00"), with :data:`MARK` when
    ``on_bound`` ({parameter: side}, as metrics.json ``calibration_bounds.at_bounds`` holds) names it."""
    text = f"{value:.{DECIMALS[name]}f}"
    if text.startswith("-") and float(text) == 0:
        text = text[1:]
    return text + (MARK if on_bound and name in on_bound else "")


def gains_text(K: Sequence[float], on_bound: Mapping[str, str] | None = None) -> str:
    """K = [k_s, k_v, k_a] as ``[0.0826, 0.655, 0.00]``."""
    return "[" + ", ".join(law_value(n, k, on_bound) for n, k in zip(GAINS, K)) + "]"


def in_theta_order(names) -> list[str]:
    """Parameter names in θ order (k_s, k_v, k_a, τ*, δ*, τ_a), any other name (a setting scale) after them."""
    order = list(DECIMALS)
    return sorted(names, key=lambda n: (order.index(n) if n in order else len(order), n))


def law_text(params: Mapping[str, float], skip: Sequence[str] = ("k_a",)) -> str:
    """A law {parameter: value} in words, ``k_s = 0.0792, k_v = 0.481, τ* = 0.10, δ* = 13.06, τ_a = 0.48``."""
    return ", ".join(f"{SYMBOLS[k]} = {law_value(k, params[k])}" for k in in_theta_order(params)
                     if k in DECIMALS and k not in skip)


def bound_words(on_bound: Mapping[str, str], bounds: Mapping[str, Sequence[float]], log_scale_bound: float) -> str:
    """``δ* = 0 (lower), τ_a = 2 (upper)``: the parameters of one fit on a bound, with the bound's value;
    a setting scale ``log_scale.<s>`` as ``λ_<s> = e^±b``."""
    out = []
    for name in in_theta_order(on_bound):
        side = on_bound[name]
        if name.startswith("log_scale."):
            out.append(f"log λ_{name.split('.', 1)[1]} = {'−' if side == 'lower' else '+'}{log_scale_bound:g} ({side})")
        else:
            out.append(f"{SYMBOLS[name]} = {bounds[name][0 if side == 'lower' else 1]:g} ({side})")
    return ", ".join(out)


def box_text(bounds: Mapping[str, Sequence[float]]) -> str:
    """The box of a fit, ``k_s 0.001-2 1/s², …, τ* 0.1-4 s`` ({parameter: [lower, upper]})."""
    return ", ".join(f"{SYMBOLS[k]} {bounds[k][0]:g}-{bounds[k][1]:g}" + (f" {UNITS[k]}" if UNITS[k] else "")
                     for k in in_theta_order(bounds))


def legend(bounds: Mapping[str, Sequence[float]]) -> str:
    """The sentence under a table that marks parameters on a bound."""
    return f"{MARK}: on a bound of the fit's box ({box_text(bounds)}): the fit stopped at the edge, not at a minimum inside it."
