"""The report's privacy section: the guarantee, ε of ``[federated] dp``, and RMSE against ε.

Reads metrics.json's ``"privacy"`` record (written by ``federated.pipelines.privacy_sweep``);
no section when the experiment configures no differential privacy. The gain of a method for
a vehicle is the RMSE of the paper's local method (``local``,
:meth:`federated.report.roles.ReportMethods.reference_local`) over the method's RMSE (mean over
test scenarios and, for the sweep, over noise seeds); 3× is the knowledge-sharing gain Exp.
1's check asks of sharing without privacy.

A recorded experiment (metrics.json ``recorded``) gets one table instead of one per method:
per level, the median over cars of each car's 60 s window speed RMSE (its test files pooled
as in :func:`federated.report.recorded_sections.car_score`; mean ± std over noise seeds of
that median), and the cars on which each private personalized model still beats the paper's
local method and the baseline law (``local`` and ``calibrated``), the non-private references beside.
"""
from __future__ import annotations

import math
import statistics

import numpy as np

from federated.report.recorded_sections import car_score
from federated.report.results import ExperimentResults
from federated.report.roles import Role, methods_of

TARGET_GAIN = 3.0  # × over local (exp1's v1_cruise: the knowledge-sharing check)
TARGET_EPSILON = 8.0  # at δ = 1e-5


def _mean_rmse(per_scenario: dict) -> float:
    return float(np.mean(list(per_scenario.values())))


def _gain(local: dict | None, vehicle: str, rmse: float) -> float | None:
    if local is None or vehicle not in local or rmse <= 0:
        return None
    return _mean_rmse(local[vehicle]) / rmse


def _cell(rmse: float, gain: float | None, std: float | None = None) -> str:
    text = f"{rmse:.3g}" + (f" ± {std:.2g}" if std is not None else "")
    return text + ("" if gain is None else f" ({gain:.2f}×)")


def _sweep_lines(sweep: dict, local_name: str | None, local: dict | None) -> list[str]:
    levels = sweep["levels"]
    vehicles = sorted(next(iter(sweep["non_private"].values())))
    lines = [
        f"RMSE against ε (δ = {sweep['delta']:g}, S = {sweep['rounds']} rounds, n = {sweep['fleet_size']} vehicles, "
        f"{sweep['repeats']} noise seed(s) per level: mean ± std over seeds, m/s"
        + (f"; in brackets the gain over `{local_name}`). " if local_name else "). ") +
        "Clip norm C: " + "; ".join(f"`{m}` {c:.3g} ({sweep['clip_source'][m]}; update norms p10/median/p90/max "
                                     + "/".join(f"{sweep['update_norms'][m][q]:.3g}" for q in ("p10", "median", "p90", "max")) + ")"
                                     for m, c in sweep["clip"].items()) + ".",
        "",
    ]
    for method in sweep["methods"]:
        lines += [f"`{method}`:", "",
                  "| z | ε (RDP) | ε (exact) | noise std on θ̂ | " + " | ".join(vehicles) + " |",
                  "| --- | --- | --- | --- | " + " | ".join("---" for _ in vehicles) + " |"]
        plain = sweep["non_private"][method]
        lines.append("| none | ∞ | ∞ | 0 | " + " | ".join(
            _cell(_mean_rmse(plain[v]), _gain(local, v, _mean_rmse(plain[v]))) for v in vehicles) + " |")
        for level in levels:
            rmse, std = level["rmse"][method], level["rmse_std"][method]
            noise = next(iter(level["noise_std"].values()))
            lines.append(f"| {level['noise_multiplier']:g} | {level['epsilon']:.3g} | {level['epsilon_exact']:.3g} | {noise:.3g} | "
                         + " | ".join(_cell(_mean_rmse(rmse[v]), _gain(local, v, _mean_rmse(rmse[v])), _mean_rmse(std[v]))
                                      for v in vehicles) + " |")
        lines += [""] + _verdict(method, sweep, local, vehicles) + [""]
    return lines


def _verdict(method: str, sweep: dict, local: dict | None, vehicles: list[str]) -> list[str]:
    """For every vehicle whose non-private gain reaches 3×: where that gain survives under DP."""
    out = []
    plain = sweep["non_private"][method]
    for v in vehicles:
        g0 = _gain(local, v, _mean_rmse(plain[v]))
        if g0 is None or g0 < TARGET_GAIN:
            continue
        by_eps = sorted(sweep["levels"], key=lambda lv: lv["epsilon"])
        gains = [(lv["epsilon"], _gain(local, v, _mean_rmse(lv["rmse"][method][v])),
                  sum(_gain(local, v, float(np.mean([runs[i] for runs in lv["rmse_runs"][method][v].values()]))) >= TARGET_GAIN
                      for i in range(sweep["repeats"]))) for lv in by_eps]
        holds = [e for e, g, _ in gains if g >= TARGET_GAIN]
        within = [(e, g, k) for e, g, k in gains if e <= TARGET_EPSILON]
        text = f"- `{v}` (non-private gain {g0:.2f}×): "
        if within:
            e, g, k = max(within, key=lambda t: t[0])
            text += (f"at ε = {e:.3g} ≤ {TARGET_EPSILON:g} the mean gain is {g:.2f}× "
                     f"({'reaching' if g >= TARGET_GAIN else 'short of'} {TARGET_GAIN:g}×"
                     f"{'' if g >= TARGET_GAIN else f' by a factor {TARGET_GAIN / g:.3g} in RMSE'}; "
                     f"{k} of {sweep['repeats']} noise seeds reach {TARGET_GAIN:g}×); ")
        else:
            text += f"no level has ε ≤ {TARGET_EPSILON:g}; "
        text += (f"a {TARGET_GAIN:g}× gain holds on average from ε = {min(holds):.3g} up" if holds
                 else f"a {TARGET_GAIN:g}× gain holds at no swept ε (largest swept ε = {by_eps[-1]['epsilon']:.3g})") + "."
        private = [lv for lv in sweep["levels"] if lv["epsilon"] <= TARGET_EPSILON]
        good = [lv for lv in sweep["levels"] if _gain(local, v, _mean_rmse(lv["rmse"][method][v])) >= TARGET_GAIN]
        if private and good and not any(lv in good for lv in private):
            # noise on θ̂ is z·C/n: n vehicles with updates of this size bring the ε ≤ 8 level's
            # noise down to the largest noise at which a 3× gain held
            z = min(lv["noise_multiplier"] for lv in private)  # the largest ε ≤ 8
            sigma = max(next(iter(lv["noise_std"].values())) for lv in good)
            clip = next(iter(sweep["clip"].values()))
            text += (f" Noise on θ̂ is z·C/n: at z = {z:g} it falls to {sigma:.3g} (the largest noise at which a "
                     f"{TARGET_GAIN:g}× gain held here) with n ≈ {math.ceil(z * clip / sigma)} vehicles of similar updates, "
                     f"not {sweep['fleet_size']}.")
        out.append(text)
    return out


def _pooled(per_file: dict, windows: dict) -> float:
    """A car's speed RMSE over its files, RMSE² weighted by each file's windows (as ``car_score``)."""
    w = sum(windows[s] for s in per_file)
    return math.sqrt(sum(per_file[s] ** 2 * windows[s] for s in per_file) / w)


def _recorded_level(metrics: dict, per_car_runs: dict, repeats: int) -> tuple[float, float, dict]:
    """(mean, std over seeds of the median over cars, {car: mean over seeds of its pooled RMSE})."""
    baseline = methods_of(metrics).baseline
    windows = {car: {s: e["windows"] for s, e in files.items()} for car, files in metrics["recorded"][baseline].items()}
    cars = sorted(per_car_runs)
    per_seed = [{c: _pooled({s: runs[i] for s, runs in per_car_runs[c].items()}, windows[c]) for c in cars}
                for i in range(repeats)]
    medians = np.array([statistics.median(seed.values()) for seed in per_seed])
    return float(medians.mean()), float(medians.std()), {c: float(np.mean([seed[c] for seed in per_seed])) for c in cars}


def _beats(scores: dict, metrics: dict, reference: str) -> int:
    return sum(car_score(metrics, reference, c, "windows") is not None and s < car_score(metrics, reference, c, "windows")[0]
               for c, s in scores.items())


def _zero_scales(runs: list, cars: list[str]) -> str:
    """'k/N': the test cars given c_r = 0, mean over seeds ('—' when no c_r was chosen, prior = "none")."""
    if not runs or runs[0] is None:
        return "—"
    return f"{np.mean([sum(run[c] == 0 for c in cars) for run in runs]):.3g}/{len(cars)}"


def _recorded_sweep_lines(sweep: dict, metrics: dict) -> list[str]:
    methods = sweep["methods"]
    table = methods_of(metrics)
    personalized = table.having(methods, Role.PERSONALIZED)
    refs = [r for r in (table.reference_local(metrics["recorded"]), table.baseline) if r in metrics["recorded"]]
    cars = sorted(next(iter(sweep["non_private"].values())))
    n = len(cars)
    head = ["z", "ε (RDP)", "ε (exact)", "noise std on θ̂"] + [f"`{m}`" for m in methods] + [
        f"`{p}` beats `{r}`" for p in personalized for r in refs] + [f"`{p}` c_r = 0" for p in personalized]
    lines = [
        f"RMSE against ε on the recorded cars (δ = {sweep['delta']:g}, S = {sweep['rounds']} rounds, "
        f"n = {sweep['fleet_size']} cars, {sweep['repeats']} noise seed(s) per level). Cells: the median over the "
        f"{n} test car(s) of each car's 60 s window speed RMSE (m/s, its test files pooled as in the scores table), "
        "mean ± std over noise seeds; 'beats': the cars whose private model (mean over seeds) has a lower RMSE than "
        "the non-private reference. Every private model's residual scale c_r is chosen again from that model and "
        "the car's own training files; 'c_r = 0': the cars whose chosen c_r is 0 (the model is the car's own law; "
        "mean over seeds). Clip norm C: "
        + "; ".join(f"`{m}` {c:.3g} ({sweep['clip_source'][m]}; update norms p10/median/p90/max "
                    + "/".join(f"{sweep['update_norms'][m][q]:.3g}" for q in ("p10", "median", "p90", "max")) + ")"
                    for m, c in sweep["clip"].items()) + ".",
        "", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    plain = {m: _recorded_level(metrics, {c: {s: [r] for s, r in f.items()} for c, f in sweep["non_private"][m].items()}, 1)
             for m in methods}
    rows = [("none", "∞", "∞", "0", plain, {m: [sweep.get("non_private_chosen", {}).get(m)] for m in methods})]
    for level in sweep["levels"]:
        noise = " / ".join(f"{v:.3g}" for v in level["noise_std"].values())
        rows.append((f"{level['noise_multiplier']:g}", f"{level['epsilon']:.3g}", f"{level['epsilon_exact']:.3g}", noise,
                     {m: _recorded_level(metrics, level["rmse_runs"][m], sweep["repeats"]) for m in methods},
                     {m: level.get("chosen", {}).get(m, [None]) for m in methods}))
    for z, eps, exact, noise, got, chosen in rows:
        cells = [f"{got[m][0]:.3f}" + ("" if z == "none" else f" ± {got[m][1]:.2g}") for m in methods]
        cells += [f"{_beats(got[p][2], metrics, r)}/{n}" for p in personalized for r in refs]
        cells += [_zero_scales(chosen[p], cars) for p in personalized]
        lines.append(f"| {z} | {eps} | {exact} | {noise} | " + " | ".join(cells) + " |")
    if refs:
        lines += ["", "Non-private references (not federated, not swept), median over the same cars: "
                  + ", ".join(f"`{r}` {statistics.median(car_score(metrics, r, c, 'windows')[0] for c in cars):.3f} m/s"
                              for r in refs) + "."]
    lines += [""] + _recorded_verdict(sweep, rows, personalized, refs, n, metrics)
    return lines


def _recorded_verdict(sweep: dict, rows: list, personalized: list[str], refs: list[str], n: int, metrics: dict) -> list[str]:
    """One sentence per personalized method: its cost at the most private level and the largest ε swept."""
    out = []
    plain = rows[0][4]
    levels = sorted(zip(sweep["levels"], rows[1:]), key=lambda t: t[0]["epsilon"])
    for p in personalized:
        parts = []
        for level, row in (levels[0], levels[-1]) if len(levels) > 1 else levels[:1]:
            got = row[4][p]
            change = 100.0 * (got[0] / plain[p][0] - 1.0)
            worst = max(got[2], key=lambda c: got[2][c] / plain[p][2][c])
            parts.append(f"at ε = {level['epsilon']:.3g} its median is {got[0]:.3f} m/s ({change:+.1f} % against "
                         f"{plain[p][0]:.3f} non-private; the car it costs most, `{worst}`, "
                         f"{100.0 * (got[2][worst] / plain[p][2][worst] - 1.0):+.1f} %)"
                         + "".join(f", beating `{r}` on {_beats(got[2], metrics, r)} of {n} cars "
                                   f"({_beats(plain[p][2], metrics, r)} non-private)" for r in refs[:1])
                         + "".join(f" and `{r}` on {_beats(got[2], metrics, r)} ({_beats(plain[p][2], metrics, r)})"
                                   for r in refs[1:]))
        out.append(f"- `{p}`: " + "; ".join(parts) + ".")
    return out


def section_privacy(results: ExperimentResults) -> str | None:
    """Differential privacy: guarantee, accountant, ε of the run, RMSE against ε."""
    privacy = results.metrics.get("privacy")
    if not privacy:
        return None
    lines = ["## Differential privacy", "",
             f"- Guarantee: {privacy['guarantee'].rstrip('.')}.",
             f"- Mechanism: {privacy['mechanism']}.",
             f"- Accountant: {privacy['accountant']}; 'exact' is the tight value for S composed Gaussian releases "
             "(analytic Gaussian mechanism, mu = sqrt(S)/z), a lower bound the RDP number stays above.", ""]
    if "post_processing" in privacy:
        lines[-1:-1] = [f"- Post-processing: {privacy['post_processing'].rstrip('.')}."]
    if "dp" in privacy:
        dp = privacy["dp"]
        lines += [f"This run's federated methods are private: C = {dp['clip']:g}, z = {dp['noise_multiplier']:g}, "
                  f"S = {dp['rounds']}, n = {dp['fleet_size']}: (ε, δ) = ({dp['epsilon']:.3g}, {dp['delta']:g}) "
                  f"(exact {dp['epsilon_exact']:.3g}); noise std on θ̂ per round z·C/n = {dp['noise_std']:.3g}.", ""]
    if "skipped" in privacy.get("sweep", {}):
        lines += [f"Privacy sweep: skipped ({privacy['sweep']['skipped']})."]
    elif "sweep" in privacy and "recorded" in results.metrics:
        n = privacy["sweep"]["fleet_size"]
        lines += _recorded_sweep_lines(privacy["sweep"], results.metrics)
        lines += ["", "The clip norm is a training-side quantity of this fleet's own non-private run: in a deployment "
                  "it must be fixed in advance (a pilot fleet, or private quantile estimation), or it leaks. Every car "
                  f"takes part in every round (no amplification by sampling) and the noise on the average is z·C/n: a "
                  f"fleet of 10·{n} cars with updates of this size pays ten times less noise than these {n}."]
    elif "sweep" in privacy:
        rmse = results.metrics.get("rmse", {})
        local = results.methods.reference_local(rmse)
        lines += _sweep_lines(privacy["sweep"], local, rmse.get(local))
        lines.append("The clip norm is a training-side quantity of this fleet's own non-private run: in a deployment it "
                     "must be fixed in advance (a pilot fleet, or private quantile estimation), or it leaks. With few "
                     "vehicles and every one in every round there is no amplification by sampling and the noise on the "
                     "average is z·C/n: a fleet of n vehicles pays n times less noise than three.")
    return "\n".join(lines).rstrip()
