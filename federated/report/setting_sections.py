"""report.md section of the law conditioned on the ACC headway setting (metrics.json ``setting_law``); None otherwise.

:func:`section_settings`: the fleet's scale of the desired distance per setting, the choice made
on the held-out-setting training folds, per car the settings it trained and was tested on and
where its law for each test file comes from, and the transfer cases (a car scored on a setting
it never drove) in their own table and figure (:mod:`federated.report.setting_figures`).
"""
from __future__ import annotations

import math
import statistics

from federated.report.fleet_law_sections import omega_lines, prior_text
from federated.report.recorded_sections import car_score, scored_cars
from federated.report.results import ExperimentResults
from federated.report.roles import ReportMethods
from federated.report.ties import at_most
from federated.report.setting_figures import FIGURE, figure_methods, transfer_cases
from federated.report.uncertainty_sections import CALIBRATED, RECAL, pooled


def compared(metrics: dict, methods: ReportMethods) -> list[str]:
    """The transfer table's columns, those scored: the figure's methods (:func:`figure_methods`: the baseline law,
    its personalized methods, the setting methods) with the GP the setting GP is built on (metrics.json
    ``setting_gp.base``) before the setting methods."""
    shown = figure_methods(methods)
    base_gp = (metrics.get("setting_gp") or {}).get("base")
    at = len(shown) - len(methods.setting_methods)
    shown = shown[:at] + ([base_gp] if base_gp and base_gp not in shown else []) + shown[at:]
    return [m for m in shown if m in metrics["recorded"]]


def _file_score(metrics: dict, method: str, car: str, stem: str) -> str:
    e = metrics["recorded"].get(method, {}).get(car, {}).get(stem)
    if e is None:
        return "—"
    return f"{e['speed_rmse_windows']:.3f} / {e['gap_rmse_windows']:.2f}"


def section_settings(results: ExperimentResults) -> str | None:
    metrics = results.metrics
    rec = metrics.get("setting_law")
    methods = results.methods
    law, setting_gp = methods.setting_methods
    base = methods.baseline
    if not rec or law not in metrics["recorded"]:
        return None
    cars = scored_cars(metrics)
    fleet = ", ".join(f"{s} λ̄ = {math.exp(v):.3f}" for s, v in rec["fleet_log_scales"].items())
    out = [f"## The law per headway setting (`{law}`)", "",
           "A segment's known condition is its car's ACC headway setting (OpenACC `Distance_setting`; the "
           "\"mixed\" files do not say each car's, so their segments are unknown). Each car fits one Eq. 1-2 law "
           "on all its training files with the desired distance scaled per setting, d*_s = λ_s·(v·τ* + δ*), "
           f"λ = 1 at the reference setting ({rec['reference']}); the unknown segments get a scale of their own "
           "(never shared, never used to predict). Each car sends only its log λ_s and its steps in s; one FedAvg "
           f"gives the fleet's scale: {fleet}. A test file of a setting the car drove uses its own λ, one it never "
           "drove the fleet's λ̄ (a setting no car drove: interpolated between its neighbours in log λ), an "
           "unknown one the car's calibrated law.", ""]
    folds = rec["transfer_folds"]
    if folds:
        out += ["Chosen on training files only: each setting a car drove beside the reference is held out (all its "
                "files of it), the car refitted on the rest and the held-out files rolled out in 60 s windows with "
                "the fleet's λ̄ (the other cars' FedAvg) and with λ = 1 (the car's reference law). "
                f"Fleet scale for unseen settings: **{'yes' if rec['use_fleet_for_unseen'] else 'no'}** (median "
                "speed RMSE lower, gap within 10 %, no more crashes).", "",
                "| held-out fold | λ̄ fleet / own λ | speed RMSE fleet / λ=1 (m/s) | gap RMSE fleet / λ=1 (m) |",
                "| --- | --- | --- | --- |"]
        for key, row in folds.items():
            out.append(f"| {key} | {math.exp(row['fleet_log_scale']):.3f} / {math.exp(row['own_log_scale']):.3f} | "
                       f"{row['fleet']['speed_rmse']:.3f} / {row['reference']['speed_rmse']:.3f} | "
                       f"{row['fleet']['gap_rmse']:.2f} / {row['reference']['gap_rmse']:.2f} |")
        med = {k: (statistics.median(r[k]["speed_rmse"] for r in folds.values()),
                   statistics.median(r[k]["gap_rmse"] for r in folds.values())) for k in ("fleet", "reference")}
        out.append(f"| median | | {med['fleet'][0]:.3f} / {med['reference'][0]:.3f} | "
                   f"{med['fleet'][1]:.2f} / {med['reference'][1]:.2f} |")
        out.append("")
    if rec.get("omega_folds"):
        prior = prior_text(rec["prior"])
        out += ["τ* and δ* trade off within a file, so each car's fit is then pulled toward the fleet's: θ̄ the FedAvg "
                f"of the cars' θ in φ = log(θ + shift) (weights: training steps; {prior}), λ̄ the fleet's scales, "
                "and the car refits with the penalty ω·(‖φ − φ̄‖² + Σ_s (log λ_s − log λ̄_s)²) over the settings it "
                "drove (its unknown segments' scale free); the λ̄ an unseen setting takes are those the cars sent "
                "before the pull. ω is one fleet value chosen on training files only: per car two folds (its training "
                "files alternately held out), the fold's fit pulled toward the fold's fleet (the other cars' fits and "
                "it) at each ω, every held-out file of a known setting rolled out in 60 s windows by the fold law of "
                "its setting; the ω with the lowest median speed RMSE, no more fold crashes than ω = 0 and a median "
                f"gap RMSE within 10 % of ω = 0's wins: **ω = {rec['omega']:g}** (m/s)².", ""]
        out += omega_lines(rec["omega_folds"]) + [""]
    out += ["Per car (test files scored as speed / gap RMSE in 60 s windows, m/s / m):", "",
            "| car | trained on | own λ | test file: setting (law) |", "| --- | --- | --- | --- |"]
    transfer = [case for case in transfer_cases(rec) if case[0] in cars]
    for c in cars:
        cr = rec["cars"].get(c)
        if cr is None:
            continue
        own = ", ".join(f"{s} {math.exp(v):.2f}" for s, v in cr["log_scales"].items())
        tests = []
        for stem, s in cr["test_files"].items():
            src = cr["law"].get(s, {}).get("source", "fallback") if s != "unknown" else "fallback"
            tests.append(f"{stem}: {s} ({src})")
        out.append(f"| {c} | {', '.join(cr['train_settings'])} | {own} | {'; '.join(tests)} |")
    out += ["", "Transfer cases (a car scored on a setting it never drove; speed / gap RMSE, 60 s windows):", ""]
    present = compared(metrics, methods)
    if transfer:
        out += ["| car | test file | setting (law) | " + " | ".join(f"`{m}`" for m in present) + " |",
                "| --- | --- | --- | " + " | ".join("---" for _ in present) + " |"]
        for c, stem, s, src in transfer:
            out.append(f"| {c} | {stem} | {s} ({src}) | "
                       + " | ".join(_file_score(metrics, m, c, stem) for m in present) + " |")
        if results.figure(FIGURE) is not None:
            out += ["", f"![transfer cases](figures/{FIGURE})"]
    else:
        out.append("None: every car is tested only on settings it drove in training.")
    gp = metrics.get("setting_gp")
    if gp is not None:
        out += ["", f"`{setting_gp}`: each car's `{gp['base']}` GP (its record and c_r) on its law per setting, "
                "conditioned on the residuals of each training segment's own setting law and rolled out with the law "
                "of the segment's setting. Its GP reads the gap in the setting's frame (gap/λ_s, where the law of s is "
                f"the reference law): **{'yes' if gp['frame'] else 'no'}**, chosen on the held-out-setting folds above"]
        folds = gp["frame_folds"]
        if folds:
            med = {k: (statistics.median(r[k]["speed_rmse"] for r in folds.values()),
                       statistics.median(r[k]["gap_rmse"] for r in folds.values())) for k in ("frame", "raw")}
            out[-1] += (f" (median speed RMSE {med['frame'][0]:.3f} in the frame / {med['raw'][0]:.3f} raw, gap "
                        f"{med['frame'][1]:.2f} / {med['raw'][1]:.2f} m, over {len(folds)} folds).")
        else:
            out[-1] += " (no fold: the frame)."
    cal = {c: car_score(metrics, base, c, "windows") for c in cars}
    out.append("")
    for method in (m for m in methods.setting_methods if m in metrics["recorded"]):
        sc = {c: car_score(metrics, method, c, "windows") for c in cars}
        out.append(f"- `{method}` over all test files: median car {statistics.median(s[0] for s in sc.values()):.3f} m/s / "
                   f"{statistics.median(s[1] for s in sc.values()):.2f} m (`{base}` "
                   f"{statistics.median(s[0] for s in cal.values()):.3f} / "
                   f"{statistics.median(s[1] for s in cal.values()):.2f}); "
                   f"≤ `{base}` (speed, ties counted) for {sum(at_most(sc[c][0], cal[c][0]) for c in cars)} of "
                   f"{len(cars)} cars; "
                   f"crashed windows {sum(s[2] for s in sc.values())}.")
    out += coverage_lines(metrics, rec, cars, methods)
    return "\n".join(out)


def _coverage(records: list[dict]) -> float | None:
    """The pooled 95 % coverage of scoring records (:func:`~federated.report.uncertainty_sections.pooled`)."""
    got = pooled(records)
    return None if got is None else got["coverage_95"]


def _cov(x: float | None) -> str:
    return "—" if x is None else f"{x:.3f}"


def coverage_lines(metrics: dict, rec: dict, cars: list[str], table: ReportMethods) -> list[str]:
    """Per car, the 95 % one-step coverage of each setting-aware method on its test files of a setting it drove
    (or an unknown one) and on its transfer files (a setting it never drove; beside it the coverage of their
    novel rows, :mod:`federated.model.evaluation.novelty`); raw → recalibrated on the training folds."""
    unc = metrics.get("uncertainty", {})
    methods = [m for m in table.setting_methods if m in unc]
    if not methods:
        return []
    transfer = {(c, stem) for c, stem, _, _ in transfer_cases(rec)}
    lo, hi = CALIBRATED
    out = ["", f"95 % one-step coverage of the methods that know the setting, each test file by the law of its "
           f"setting (raw → recalibrated on the training folds; calibrated in [{lo:.2f}, {hi:.2f}]); a transfer "
           "file's novel rows are those far from every training row of the car:", "",
           "| car | " + " | ".join(f"`{m}` settings it drove | `{m}` transfer (novel rows)" for m in methods) + " |",
           "| --- | " + " | ".join("--- | ---" for _ in methods) + " |"]
    inside: dict[str, list[bool]] = {m: [] for m in methods}
    for c in cars:
        cells = []
        for m in methods:
            files = unc[m].get(c, {})
            parts = []
            for is_transfer in (False, True):
                got = [r for stem, r in sorted(files.items()) if ((c, stem) in transfer) == is_transfer]
                raw = _coverage([r["one_step"] for r in got])
                recal = _coverage([r[RECAL] for r in got if RECAL in r]) if all(RECAL in r for r in got) else None
                cell = _cov(raw) + (f" → {_cov(recal)}" if recal is not None else "")
                if is_transfer and got:
                    novel = [r["novelty"]["novel"] for r in got if r.get("novelty", {}).get("novel", {}).get("points")]
                    cell += f" ({_cov(_coverage(novel))})" if novel else " (no novel rows)"
                elif not is_transfer and raw is not None:
                    inside[m].append(lo <= raw <= hi)
                parts.append(cell)
            cells += parts
        out.append(f"| {c} | " + " | ".join(cells) + " |")
    out.append("")
    out += [f"- `{m}`: raw coverage calibrated on the settings driven for {sum(v)} of {len(v)} cars." for m, v in inside.items()]
    return out
