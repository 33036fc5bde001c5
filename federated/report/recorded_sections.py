"""report.md sections of an experiment on recorded data (metrics.json ``recorded``); None otherwise.

- :func:`section_recorded_scores`: per car and method, speed / gap RMSE of open-loop
  rollouts on the held-out files, 60 s windows (headline) and whole segments, crashes.
- :func:`section_calibrated`: each car's calibrated Eq. 1-2, its analytic peak gain, the
  empirical 8-follower platoon verdict (replay.json, after ``make replay``) beside the
  published finding that commercial ACC is string-unstable.
- :func:`section_residual_scale`: the residual scale c_r each (method, car) was given, and how.
- :func:`section_recorded_targets`: the learned models checked against the calibrated law, from metrics.json.

A car's score over its test files pools the files' samples: RMSE² weighted by the number
of 60 s windows (windows, and whole segments alike; every window is ≤ 90 s).
"""
from __future__ import annotations

import math
import statistics

from federated.report.law_parameters import law_value, legend
from federated.report.results import ExperimentResults
from federated.report.roles import ReportMethods, Role, methods_of
from federated.report.ties import at_most, beats


def car_score(metrics: dict, method: str, car: str, kind: str) -> tuple[float, float, int] | None:
    """(speed RMSE m/s, gap RMSE m, crashes) of a car over its test files; ``kind`` "windows" | "whole"."""
    files = metrics["recorded"].get(method, {}).get(car)
    if not files:
        return None
    w = sum(e["windows"] for e in files.values())
    sp = math.sqrt(sum(e[f"speed_rmse_{kind}"] ** 2 * e["windows"] for e in files.values()) / w)
    gp = math.sqrt(sum(e[f"gap_rmse_{kind}"] ** 2 * e["windows"] for e in files.values()) / w)
    return sp, gp, sum(e[f"crashes_{kind}"] for e in files.values())


def scored_cars(metrics: dict) -> list[str]:
    """The cars of a recorded experiment's scores (those of its baseline law), sorted."""
    return sorted(metrics.get("recorded", {}).get(methods_of(metrics).baseline, {}))


def _median(metrics: dict, method: str, kind: str, index: int) -> float:
    return statistics.median(car_score(metrics, method, c, kind)[index] for c in scored_cars(metrics))


def section_recorded_scores(results: ExperimentResults) -> str | None:
    metrics = results.metrics
    if "recorded" not in metrics or not scored_cars(metrics):  # no test files: section_rmse says nothing was scored
        return None
    methods = results.methods.order(metrics["recorded"])
    cars = scored_cars(metrics)
    who = "The network's AVs" if results.from_network else "Recorded cars"
    out = [f"## {who}: open-loop rollouts on the held-out files", "",
           "Each model is rolled out along the recorded leader from the recorded state, its own speed and gap fed "
           "back, against the recorded follower. Headline: 60 s windows, each started from the recorded state "
           "(the recorded spacing drifts against the integrated speeds over a whole file). Cells: speed RMSE m/s / "
           "gap RMSE m (crashed rollouts, gap < 0, in brackets). `rmse` in metrics.json is the window speed RMSE."]
    for kind, title in (("windows", "60 s windows"), ("whole", "whole segments")):
        out += ["", f"### {title}", "", "| car | " + " | ".join(methods) + " |", "| --- |" + " --- |" * len(methods)]
        for car in cars + ["median"]:
            cells = []
            for m in methods:
                if car == "median":
                    cells.append(f"{_median(metrics, m, kind, 0):.3f} / {_median(metrics, m, kind, 1):.2f}")
                    continue
                s = car_score(metrics, m, car, kind)
                cells.append("—" if s is None else f"{s[0]:.3f} / {s[1]:.2f}" + (f" ({s[2]})" if s[2] else ""))
            out.append(f"| {'**median**' if car == 'median' else car} | " + " | ".join(cells) + " |")
    figs = results.figures("recorded")
    if figs:
        out += ["", "Recorded vs rollout speed and gap, per method (first segment of each test file): "
                + ", ".join(f"[{p.stem}](figures/recorded/{p.name})" for p in figs) + "."]
    return "\n".join(out)


def _empirical(results: ExperimentResults, car: str) -> str:
    replay = results.replay or {}
    cars = (replay.get("string_stability") or {}).get("cars") or {}  # federated.replay.recorded_stability
    entry = (cars.get(car) or {}).get("empirical")
    if isinstance(entry, dict) and "not_run" in entry:
        return f"not run: {entry['not_run']}"
    if not isinstance(entry, dict) or "string_stable" not in entry:
        return "— (run `make replay`)"
    ratio = entry.get("amplitude_ratio")
    verdict = "stable" if entry["string_stable"] else "**unstable**"
    return verdict + (f" (ratio {ratio:.3g})" if isinstance(ratio, (int, float)) else "")


def section_calibrated(results: ExperimentResults) -> str | None:
    metrics = results.metrics
    cal = metrics.get("calibrated")
    if not cal:
        return None
    out = ["## Calibrated Eq. 1-2 per car, and string stability", "",
           "Fitted on the car's training files only (open-loop rollouts of whole segments, actuator lag, "
           "`sim.recorded.calibration`); k_a is held at 0 (not identifiable beside k_s, k_v, τ_a). Analytic peak gain of "
           "G(s) = (k_v·s + k_s)/(τ_a·s³ + (1 − k_a)·s² + (k_v + k_s·τ*)·s + k_s) (`sim.stability`); > 1 means a "
           "disturbance grows along a platoon. Empirical: 8 followers of this law behind the oscillation "
           "(`make replay`, replay.json).", "",
           "| car | k_s (1/s²) | k_v (1/s) | τ* (s) | δ* (m) | τ_a (s) | one-step residual σ (m/s²) | peak gain | analytic | empirical |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    unstable = 0
    record = metrics.get("calibration_bounds") or {}
    for car, c in sorted(cal.items()):
        unstable += not c["string_stable"]
        sides = (record.get("at_bounds") or {}).get(results.methods.baseline, {}).get(car)
        cells = [law_value("k_s", c["K"][0], sides), law_value("k_v", c["K"][1], sides), law_value("tau", c["tau"], sides),
                 law_value("delta", c["delta"], sides), law_value("actuator_lag", c["actuator_lag"], sides)]
        out.append(f"| {car} | {' | '.join(cells)} | {c['residual_std']:.3f} | {c['peak_gain']:.3f} | "
                   f"{'stable' if c['string_stable'] else '**unstable**'} | {_empirical(results, car)} |")
    if record:
        out += ["", legend(record["bounds"]) + " Which fits, and what the data fix instead: *Law fits on a bound*."]
    out += ["", f"{unstable} of {len(cal)} calibrated laws are string-unstable analytically. The published "
            "finding for the same campaign and for other production systems is that commercial ACC is "
            "string-unstable (Makridis et al. 2021, OpenACC; Gunter et al. 2020, seven 2018 models): "
            + ("our calibrations agree." if unstable == len(cal) else
               "where a calibration here says stable, the fitted laws (large τ_a, small k_s) are "
               "the cause to examine; the empirical platoon verdict is the check.")]
    return "\n".join(out)


def section_residual_scale(results: ExperimentResults) -> str | None:
    metrics = results.metrics
    scales = metrics.get("residual_scale")
    if not scales:
        return None
    prior = metrics["settings"].get("prior", {})
    cars = scored_cars(metrics) or sorted({c for per_car in scales.values() for c in per_car})  # no test files: every car
    methods = results.methods
    out = ["## Residual scale c_r (chosen on training files only)", "",
           f"Prior mean: each car's calibrated law; prediction = law + c_r·(residual GP). Mode "
           f"`{prior.get('residual_scale')}`, grid {prior.get('residual_scales')}: per (method, car), the residual GP "
           "(its trained θ) is conditioned on all but one training file and rolled out in 60 s windows of the held-out "
           "file (a car with one training file: its halves); the c_r with the lowest pooled speed RMSE among those "
           "without a crash and with gap RMSE within 10 % of c_r = 0 wins. Test files are never read. A model with "
           "c_r = 0 is its car's law alone, in the memoryless form (actuator state estimated from the last applied "
           f"acceleration): its difference from `{methods.baseline}` (exact rollout carrying the actuator state) is that "
           "estimate's, not learning.", "",
           "| method | " + " | ".join(cars) + " |", "| --- |" + " --- |" * len(cars)]
    for m in methods.order(scales):
        out.append(f"| {m} | " + " | ".join(f"{scales[m].get(c, float('nan')):g}" for c in cars) + " |")
    return "\n".join(out)


def checked_methods(methods: ReportMethods, present) -> list[str]:
    """The personalized methods of ``present`` checked against the baseline law, the learned ones first; those
    that know the headway setting are checked in their own section."""
    return [m for m in methods.having(methods.learned_first(present), Role.PERSONALIZED)
            if m not in methods.setting_methods]


def one_file_pairs(methods: ReportMethods, checked: list[str]) -> list[tuple[str, str | None, str | None]]:
    """(personalized method, its local, its fleet's one model) for each checked method; a method of a family the
    experiment does not learn is also set beside each learned family's local and pooled methods."""
    out = []
    for m in checked:
        out.append((m, methods.of(m, Role.LOCAL), methods.fleet_model_of(m)))
        if methods.family(m) not in methods.learned_families:
            out += [(m, methods.of(m, Role.LOCAL, f), methods.of(m, Role.POOLED, f)) for f in methods.learned_families]
    return out


def targets(metrics: dict) -> list[tuple[str, bool, str]]:
    """The checks against the baseline law: (what, holds, the numbers). Headline = 60 s windows; one-file checks when
    the experiment name says ``onefile``."""
    cars = scored_cars(metrics)
    methods = methods_of(metrics)
    base = methods.baseline
    rec = metrics["recorded"]
    checked = checked_methods(methods, rec)
    out = []
    for m in checked:
        cal = {c: car_score(metrics, base, c, "windows") for c in cars}
        own = {c: car_score(metrics, m, c, "windows") for c in cars}
        med_m, med_c = _median(metrics, m, "windows", 0), _median(metrics, base, "windows", 0)
        better = sum(at_most(own[c][0], cal[c][0]) for c in cars)
        gap_m, gap_c = _median(metrics, m, "windows", 1), _median(metrics, base, "windows", 1)
        out.append((f"`{m}` ≤ `{base}` speed RMSE, median car", at_most(med_m, med_c),
                    f"{med_m:.3f} vs {med_c:.3f} m/s ({(med_m - med_c) / med_c:+.1%})"))
        need = math.ceil(0.6 * len(cars))  # 6 of 10
        out.append((f"`{m}` ≤ `{base}` speed RMSE for ≥ {need} of {len(cars)} cars", better >= need,
                    f"{better} of {len(cars)}"))
        out.append((f"`{m}` gap RMSE within 10 % of `{base}`'s, median car", gap_m <= 1.1 * gap_c,
                    f"{gap_m:.2f} vs {gap_c:.2f} m ({(gap_m - gap_c) / gap_c:+.1%})"))
    for m in [p for p in [base] + checked if p in rec]:
        crashes = sum(car_score(metrics, m, c, k)[2] for c in cars for k in ("windows", "whole"))
        out.append((f"no rollout of `{m}` crashes", crashes == 0, f"{crashes} crashed rollouts (windows + whole)"))
    if "onefile" in metrics["experiment"]:
        for m, loc, poo in one_file_pairs(methods, checked):
            if loc in rec:
                n = sum(beats(car_score(metrics, m, c, "windows")[0], car_score(metrics, loc, c, "windows")[0])
                        for c in cars)
                need = math.ceil(0.7 * len(cars))  # 7 of 10
                out.append((f"one file: `{m}` beats `{loc}` for ≥ {need} of {len(cars)} cars", n >= need, f"{n} of {len(cars)}"))
            if poo in rec:
                a, b = _median(metrics, m, "windows", 0), _median(metrics, poo, "windows", 0)
                out.append((f"one file: `{m}` beats `{poo}` for the median car", beats(a, b), f"{a:.3f} vs {b:.3f} m/s"))
    return out


def section_recorded_targets(results: ExperimentResults) -> str | None:
    metrics = results.metrics
    if "recorded" not in metrics or not scored_cars(metrics):
        return None
    rows = targets(metrics)
    out = ["## Checks against the calibrated law (60 s windows on the held-out files)", "",
           "Speed RMSE: \"beats\" is lower by at least the resolution at the top of this report, \"≤\" is lower "
           "or tied. "
           "SUMO replay collisions: see the replay sections.", "",
           "| check | holds | measured |", "| --- | --- | --- |"]
    out += [f"| {what} | {'**yes**' if ok else 'no'} | {numbers} |" for what, ok, numbers in rows]
    return "\n".join(out)
