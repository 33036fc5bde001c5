"""Report sections of a fleet experiment: learning curves and what they show, the replay sample.

Each a function of the results folder (:class:`ExperimentResults`); None for an
experiment without a fleet (metrics.json has no ``fleet``) or before ``make replay``.
"""
from __future__ import annotations

import math

from federated.report.fleet_figures import FIGURE
from federated.report.learning_curves import bucket_label, curves, targets
from federated.report.results import ExperimentResults
from federated.report.roles import Role
from federated.report.ties import best_text


def _fmt(x: float) -> str:
    return "∞" if math.isinf(x) else f"{x:.3g}"


def section_learning_curves(results: ExperimentResults) -> str | None:
    metrics = results.metrics
    per_family = curves(metrics)
    if not per_family:
        return None
    fleet = metrics["fleet"]
    out = ["## Fleet learning curves", "",
           f"{len(fleet['vehicle_family'])} vehicles in {len(per_family)} families. Test rollout speed RMSE (m/s, "
           "mean over a vehicle's test scenarios) against the minutes of its own training data: median over the "
           "bucket's vehicles [25th-75th percentile]. Only test scenarios are scored; nothing is chosen on them.", ""]
    for family, per_method in per_family.items():
        methods = [m for m, pts in per_method.items() if pts]
        buckets = sorted({p.bucket for m in methods for p in per_method[m]})
        model = fleet.get("families", {}).get(family, {}).get("model", "")
        out += [f"**{family}**" + (f" (`{model}`)" if model else ""), "",
                "| data | vehicles | " + " | ".join(f"`{m}`" for m in methods) + " |",
                "| --- | --- | " + " | ".join("---" for _ in methods) + " |"]
        for b in buckets:
            cells, count = [], 0
            for m in methods:
                p = next((p for p in per_method[m] if p.bucket == b), None)
                count = max(count, p.count if p else 0)
                cells.append("–" if p is None else f"{p.median:.3g} [{p.q25:.3g}-{p.q75:.3g}]")
            out.append(f"| {bucket_label(b)} | {count} | " + " | ".join(cells) + " |")
        out.append("")
    if results.figure(FIGURE) is not None:
        out += [f"![learning curves](figures/{FIGURE})", ""]
    out += ["### Does sharing pay? (median vehicle of each family)", "",
            "personalized* ≤ local* in every data-size bucket, and ≤ pooled* in the largest "
            "(* = the same prior mean on both sides).", "",
            "| family | methods | worst personalized/local (bucket) | | personalized/pooled, largest bucket | |",
            "| --- | --- | --- | --- | --- | --- |"]
    for t in targets(metrics):
        pooled = "–" if t.pooled_ratio is None else _fmt(t.pooled_ratio)
        verdict = "–" if t.pooled_met is None else ("holds" if t.pooled_met else "**does not hold**")
        pooled_name = f", `{t.pooled}`" if t.pooled else ""
        out.append(f"| {t.family} | `{t.personalized}` vs `{t.local}`{pooled_name} | {_fmt(t.worst_local_ratio)} "
                   f"({bucket_label(t.worst_bucket)}) | {'holds' if t.local_met else '**does not hold**'} | {pooled} "
                   f"({bucket_label(t.largest_bucket)}) | {verdict} |")
    out += ["", "Reading the curves (medians of each family, m/s):", ""]
    for family, per_method in per_family.items():
        local = {m: per_method[m] for m in results.methods.having(per_method, Role.LOCAL) if per_method.get(m)}
        if not local:
            continue
        first = min(pts[0].bucket for pts in local.values())
        own = {m: pts[0].median for m, pts in local.items() if pts[0].bucket == first}
        at_small = {m: pts[0].median for m, pts in per_method.items() if pts and pts[0].bucket == first}
        last = {m: pts[-1].median for m, pts in per_method.items() if pts}
        out.append(f"- {family}: with the least data ({bucket_label(first)}) the local models already reach "
                   f"{best_text(own)} (best there: {best_text(at_small)}); with the most, the best is "
                   f"{best_text(last)}.")
    out += ["", "Best: the lowest median, or every method tied with it (the resolution at the top of this report)."]
    return "\n".join(out)


def section_replay_sample(results: ExperimentResults) -> str | None:
    replay = results.replay
    if not replay or "sample" not in replay:
        return None
    sample = replay["sample"]
    out = ["## Closed-loop replay of a fleet sample", "",
           f"{sample['size']} of {sample['fleet_size']} vehicles, seeded, stratified by family: "
           + ", ".join(f"{f} {len(vs)}" for f, vs in sample["families"].items()) + ". "
           "Collision onsets SUMO detected over the sample's test scenarios (vehicles with at least one):", "",
           "| controller | " + " | ".join(sample["families"]) + " | all |",
           "| --- | " + " | ".join("---" for _ in sample["families"]) + " | --- |"]

    def row(label: str, per_vehicle: dict) -> str:
        cells, total, hit = [], 0, 0
        for vs in sample["families"].values():
            n = sum(m.get("collisions", 0) for v in vs for m in per_vehicle.get(v, {}).values())
            k = sum(1 for v in vs if any(m.get("collisions", 0) for m in per_vehicle.get(v, {}).values()))
            err = sum(1 for v in vs for m in per_vehicle.get(v, {}).values() if "error" in m)
            cells.append(f"{n} ({k})" + (f", {err} not run" if err else ""))
            total, hit = total + n, hit + k
        return f"| {label} | " + " | ".join(cells) + f" | {total} ({hit}) |"

    out.append(row("true controller", replay["true"]))
    for method in replay["methods"]:
        out.append(row(f"`{method}`", replay["replay"].get(method, {})))
    return "\n".join(out)
