"""report.md section of the fleet prior of the Eq. 1-2 law (metrics.json ``fleet_law``); None otherwise.

:func:`section_fleet_law`: the FedAvg prior θ̄, the personalization weight ω and its choice
(the medians over cars of the leave-one-training-file-out fold scores per ω, read from
metrics.json), and the test scores of the baseline law and of the methods of its family (``calibrated`` /
``federated_calibrated`` / ``personalized_calibrated``: median car, cars ≤ the baseline).
"""
from __future__ import annotations

import statistics

from federated.report.law_parameters import law_text
from federated.report.recorded_sections import car_score, scored_cars
from federated.report.results import ExperimentResults
from federated.report.roles import Role
from federated.report.ties import at_most


def prior_text(prior: dict) -> str:
    """A fleet prior θ̄ ({parameter: value}, as metrics.json records it) in words, k_a (held at 0) left out."""
    return law_text(prior)


def omega_lines(folds: dict) -> list[str]:
    """The table of a personalization weight's choice: per ω, the medians over cars of the fold speed and gap
    RMSE and the fold crashes (``folds`` car → ω → pooled fold scores, as metrics.json records them)."""
    out = ["| ω (m/s)² | fold speed RMSE, median car (m/s) | fold gap RMSE, median car (m) | fold crashes |",
           "| --- | --- | --- | --- |"]
    for key in next(iter(folds.values())):
        sp = statistics.median(folds[c][key]["speed_rmse"] for c in folds)
        gp = statistics.median(folds[c][key]["gap_rmse"] for c in folds)
        cr = sum(folds[c][key]["crashes"] for c in folds)
        out.append(f"| {key} | {sp:.3f} | {gp:.2f} | {cr} |")
    return out


def section_fleet_law(results: ExperimentResults) -> str | None:
    metrics = results.metrics
    fl = metrics.get("fleet_law")
    if not fl:
        return None
    cars = scored_cars(metrics)
    prior = prior_text(fl["prior"])
    omega = fl["omega"]
    table = results.methods
    base = table.baseline
    laws = table.family_methods(base, metrics["recorded"])  # the baseline and the methods of its family
    fleet = next(iter(table.built_on(base, Role.FEDERATED)), "—")
    personal = next(iter(table.built_on(base, Role.PERSONALIZED)), "—")
    out = ["## Fleet prior of the law (federated calibration + personalization)", "",
           "Each car sends φ_v = log(θ_v + shift) of its calibrated law; the server averages once with the FedAvg "
           f"weights α_v = n_v/Σn (training steps): θ̄ = exp(Σ α_v φ_v) − shift = ({prior}). "
           f"`{fleet}` drives every car with θ̄; `{personal}` refits each car on its own "
           "files with the penalty ω·‖φ − φ̄‖². ω is one fleet value chosen on training files only: per car and fold "
           "(two folds: the training files alternately held out; one-file cars: the file's halves) the law is "
           "refitted on the other files, the fold prior "
           "averages the other cars' laws with it, and the held-out file is rolled out in 60 s windows. The ω with "
           "the lowest median speed RMSE among those with no more fold crashes than ω = 0 and a median gap RMSE "
           f"within 10 % of ω = 0's wins: **ω = {'inf' if omega is None else f'{omega:g}'}** (m/s)².", ""]
    out += omega_lines(fl["omega_folds"])
    out += ["", "Test files (60 s windows):", "", "| method | speed RMSE, median car (m/s) | gap RMSE, median car (m) | "
            f"cars ≤ {base} (speed; ties count) | crashed windows |", "| --- | --- | --- | --- | --- |"]
    for m in laws:
        sc = {c: car_score(metrics, m, c, "windows") for c in cars}
        cal = {c: car_score(metrics, base, c, "windows") for c in cars}
        out.append(f"| {m} | {statistics.median(s[0] for s in sc.values()):.3f} | "
                   f"{statistics.median(s[1] for s in sc.values()):.2f} | "
                   f"{sum(at_most(sc[c][0], cal[c][0]) for c in cars)} of {len(cars)} | {sum(s[2] for s in sc.values())} |")
    return "\n".join(out)
