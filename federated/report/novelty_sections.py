"""report.md section from metrics.json ``uncertainty.*.novelty``: do the intervals hold off the training data?

Each test row is *familiar* or *novel* by its nearest training row of the same vehicle
(:mod:`federated.model.evaluation.novelty`: novel = further than d*, the 99 % quantile of how far a
held-out training file's rows lie from the vehicle's other training files; test data never
used to draw the line). Every number is read from metrics.json.
"""
from __future__ import annotations

from federated.report.results import ExperimentResults
from federated.report.roles import ReportMethods, Role
from federated.report.uncertainty_sections import CALIBRATED, pooled, uncertainty_of, verdict

MAX_ROWS = 20  # (vehicle, scenario) rows in the table, the most novel first


def _pooled(unc: dict, method: str, part: str) -> dict | None:
    """Point-weighted {"points", "coverage_95", "nlpd"} of ``part`` ("familiar" | "novel") over every entry."""
    return pooled([r["novelty"][part] for per_s in unc.get(method, {}).values() for r in per_s.values()
                   if "novelty" in r and r["novelty"][part]["points"]])


def columns(table: ReportMethods, methods: list[str]) -> list[str]:
    """The per-vehicle table's columns: the paper family's headline methods (:meth:`ReportMethods.headline`), then
    the baseline law and its personalized methods; the first six when none of those is there."""
    law = [table.baseline] if table.baseline in methods else []
    law += [m for m in table.family_methods(table.baseline, methods) if table.role(m) is Role.PERSONALIZED] if law else []
    return table.headline(methods) + law or methods[:6]


def section_novelty(results: ExperimentResults) -> str | None:
    unc = uncertainty_of(results.metrics)
    table = results.methods
    methods = [m for m in table.order(unc) if any("novelty" in r for per_s in unc[m].values() for r in per_s.values())]
    if not methods:
        return None
    shown = columns(table, methods)
    first = unc[methods[0]]
    entries = sorted(((v, s, r["novelty"]) for v, per_s in first.items() for s, r in per_s.items() if "novelty" in r),
                     key=lambda e: (-e[2]["novel_fraction"], e[0], e[1]))
    out = ["## Known territory: familiar vs novel test rows", "",
           "A test row is *novel* when its nearest training row of the same vehicle (one-step inputs in the "
           "features' standardised units) is further than d*, the 99 % quantile of how far the rows of a held-out "
           "training file lie from the vehicle's other training files (halves for a vehicle with one file); else "
           "*familiar*. The line is drawn from training data only and is the same for every method. A model that "
           "knows its territory keeps its 95 % coverage on the novel rows by widening its intervals there; one "
           "whose coverage drops there is guessing without saying so.", ""]
    pooled = [(m, _pooled(unc, m, "familiar"), _pooled(unc, m, "novel")) for m in methods]
    novel_points = sum(e[2]["novel"]["points"] for e in entries)
    total = sum(e[2]["familiar"]["points"] + e[2]["novel"]["points"] for e in entries)
    if total:
        out.append(f"Novel rows: {novel_points} of {total} test rows ({novel_points / total:.1%}).")
    if novel_points:
        out += ["", "| method | cov. 95 % familiar | cov. 95 % novel | NLPD familiar | NLPD novel | off the data |",
                "| --- | --- | --- | --- | --- | --- |"]
        for m, fam, nov in pooled:
            if fam is None or nov is None:
                continue
            out.append(f"| {m} | {fam['coverage_95']:.3f} | {nov['coverage_95']:.3f} | {fam['nlpd']:.3f} | "
                       f"{nov['nlpd']:.3f} | {verdict(nov['coverage_95'])} |")
        lo = CALIBRATED[0]
        holds = [m for m, _, nov in pooled if nov and nov["coverage_95"] >= lo]
        out += ["", (f"Coverage holds (≥ {lo:.2f}) on the novel rows for: " + ", ".join(f"`{m}`" for m in holds) + "."
                     if holds else f"No method keeps its 95 % coverage ≥ {lo:.2f} on the novel rows.")]
    rows = [e for e in entries if e[2]["novel"]["points"]][:MAX_ROWS]
    if rows:
        out += ["", "Per vehicle and test scenario with novel rows (the most novel first; cov. 95 % familiar / novel):",
                "", "| vehicle | scenario | novel rows | d* | " + " | ".join(shown) + " |",
                "| --- " * (4 + len(shown)) + "|"]
        for v, s, nv in rows:
            cells = [v, s, f"{nv['novel']['points']} ({nv['novel_fraction']:.1%})", f"{nv['threshold']:.3g}"]
            for m in shown:
                r = unc.get(m, {}).get(v, {}).get(s, {}).get("novelty")
                cells.append(f"{r['familiar']['coverage_95']:.2f} / {r['novel']['coverage_95']:.2f}"
                             if r and r["familiar"]["points"] and r["novel"]["points"] else "—")
            out.append("| " + " | ".join(cells) + " |")
        more = sum(1 for e in entries if e[2]["novel"]["points"]) - len(rows)
        if more > 0:
            out.append(f"\n… and {more} more with novel rows (metrics.json `uncertainty.<method>.<vehicle>.<scenario>.novelty`).")
    return "\n".join(out)
