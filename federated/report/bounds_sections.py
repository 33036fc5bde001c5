"""report.md section of the law fits that stopped on a bound (metrics.json ``calibration_bounds``); None otherwise.

:func:`section_calibration_bounds`: per method whose law is fitted per car and per car, the
parameters left on a bound of the fit's box; per car the speeds of its training data and the
desired gap τ*·v̄ + δ* they fix. A fit at about one speed v̄ sees the desired distance
d* = τ*·v + δ* only near v̄: moving τ* by Δτ and δ* by −Δτ·v̄ changes d* over the training
speeds by σ_v·Δτ RMS (σ_v their standard deviation), so a fit that pushed τ* or δ* onto a
bound traded one for the other along that line: the data fix τ*·v̄ + δ*, not τ* and δ*
apart. :func:`bound_counts` is what the results page summarises.
"""
from __future__ import annotations

from collections import Counter

from federated.report.law_parameters import SYMBOLS, bound_words, box_text, in_theta_order, law_value, legend
from federated.report.results import ExperimentResults
from federated.report.roles import ReportMethods

TRADE = ("tau", "delta")  # the two parameters of d* = τ*·v + δ*


def bound_counts(record: dict, methods: ReportMethods) -> dict[str, tuple[int, int, Counter]]:
    """{method: (fits with a parameter on a bound, fits, Counter of parameter → fits)} of ``calibration_bounds``,
    in ``methods``' table order."""
    out = {}
    for method in methods.order(record["at_bounds"]):
        per_car = record["at_bounds"][method]
        counts = Counter(name for sides in per_car.values() for name in sides)
        out[method] = (sum(1 for sides in per_car.values() if sides), len(per_car), counts)
    return out


def counts_text(counts: Counter) -> str:
    """``δ* 7, τ* 2``: how many fits have each parameter on a bound."""
    return ", ".join(f"{SYMBOLS.get(k, 'λ_' + k.split('.', 1)[-1])} {counts[k]}"
                     for k in sorted(in_theta_order(counts), key=lambda k: -counts[k]))


def tau_delta_traded(record: dict, car: str, baseline: str) -> bool:
    """Whether the car's fit of the ``baseline`` law left τ* or δ* on a bound (the data fix τ*·v̄ + δ*, not the
    two apart)."""
    sides = record["at_bounds"].get(baseline, {}).get(car, {})
    return any(p in sides for p in TRADE)


def section_calibration_bounds(results: ExperimentResults) -> str | None:
    metrics = results.metrics
    record = metrics.get("calibration_bounds")
    if not record:
        return None
    bounds, scale = record["bounds"], record["log_scale_bound"]
    table = results.methods
    base = table.baseline
    out = ["## Law fits on a bound", "",
           f"A law is fitted inside a box ({box_text(bounds)}; a setting scale |log λ| ≤ {scale:g}). A fitted parameter that ends on the edge of the box is "
           "where the fit stopped, not a minimum inside it: the number is the bound, not a property of the car. "
           "Per method whose law is fitted for each car (the parameters the law drives with):", ""]
    for method, (hit, n, counts) in bound_counts(record, table).items():
        out.append(f"- `{method}`: {hit} of {n} fits with a parameter on a bound" + (f" ({counts_text(counts)})" if hit else "") + ".")
    cars = sorted(record["training_speeds"])
    methods = table.order(record["at_bounds"])
    out += ["", "| car | " + " | ".join(f"`{m}`" for m in methods) + " |", "| --- |" + " --- |" * len(methods)]
    for car in cars:
        cells = [bound_words(record["at_bounds"][m].get(car, {}), bounds, scale) or "—" for m in methods]
        out.append(f"| {car} | " + " | ".join(cells) + " |")
    cal = metrics.get("calibrated", {})
    out += ["", "What the training data fix: the desired distance of Eq. 1-2 is d* = τ*·v + δ*. Moving τ* by Δτ and "
            "δ* by −Δτ·v̄ leaves d* at the mean training speed v̄ as it is and changes it over the training speeds "
            "by only σ_v·Δτ RMS, so data at about one speed fix τ*·v̄ + δ*, not τ* and δ* apart. Where a car's "
            f"`{base}` fit put τ* or δ* on a bound, it traded one for the other to the edge: read its τ*·v̄ + δ*, "
            "not τ* or δ* alone.", "",
            "| car | training speeds, 5th-95th percentile (m/s) | v̄ (m/s) | σ_v (m/s) | τ* (s) | δ* (m) | τ*·v̄ + δ* (m) "
            "| change of d* for Δτ = 0.1 s (m RMS) | τ* and δ* apart |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for car in cars:
        sp = record["training_speeds"][car]
        law = cal.get(car, {})
        sides = record["at_bounds"].get(base, {}).get(car, {})
        tau = law_value("tau", law["tau"], sides) if "tau" in law else "—"
        delta = law_value("delta", law["delta"], sides) if "delta" in law else "—"
        verdict = ("**not identified** (the fit traded them to a bound)" if tau_delta_traded(record, car, base)
                   else "fit inside the box")
        out.append(f"| {car} | {sp['p05']:.1f}-{sp['p95']:.1f} | {sp['mean']:.1f} | {sp['std']:.2f} | {tau} | {delta} | "
                   f"{sp['desired_gap']:.1f} | {0.1 * sp['std']:.2f} | {verdict} |")
    out += ["", legend(bounds)]
    return "\n".join(out)
