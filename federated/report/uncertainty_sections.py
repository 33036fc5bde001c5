"""report.md sections from metrics.json's ``uncertainty``: scores, calibration verdicts, sharing vs local, expected behaviour.

A method's 95 % intervals on a (vehicle, scenario) are called *calibrated* when their
coverage lies in [0.90, 0.98] (the band this project calls calibrated), *under-confident* (too wide)
above it and *over-confident* (too narrow) below it. Every number is read from
metrics.json; nothing here is fixed in advance.

Recorded experiments also carry ``one_step_recalibrated`` (the predictive recalibrated on
training-file folds, :mod:`federated.model.selection.recalibration`, metrics.json ``recalibration``):
the tables show it beside the raw scores, the expectations are checked on each.
"""
from __future__ import annotations

import statistics

from federated.report.results import ExperimentResults
from federated.report.roles import ReportMethods, Role

CALIBRATED = (0.90, 0.98)  # 95 % coverage band called calibrated
TIE = 0.01  # nats/point: an NLPD difference below this is reported as "about equal"
ROLLOUT_TARGET = 0.80  # fraction of the recorded speed inside the 5-95 % rollout band


VERDICTS = ("calibrated", "over-confident", "under-confident")  # of intervals, in the tallies' order


def verdict(coverage_95: float) -> str:
    lo, hi = CALIBRATED
    good, narrow, wide = VERDICTS
    return good if lo <= coverage_95 <= hi else wide if coverage_95 > hi else narrow


def uncertainty_of(metrics: dict) -> dict:
    return metrics.get("uncertainty") or {}


def _scenarios(unc: dict) -> list[str]:
    return sorted({s for per_v in unc.values() for per_s in per_v.values() for s in per_s})


def _held_out(metrics: dict, vehicle: str, scenario: str) -> bool:
    return scenario not in metrics["settings"]["vehicles"].get(vehicle, {}).get("train", [])


RECAL = "one_step_recalibrated"


def _has_recal(unc: dict) -> bool:
    return any(RECAL in r for per_v in unc.values() for per_s in per_v.values() for r in per_s.values())


def pooled(rows: list[dict]) -> dict | None:
    """{"points", "coverage_95", "nlpd"} of scoring records pooled, point-weighted (exact); None for no point."""
    n = sum(r["points"] for r in rows)
    if not n:
        return None
    return {"points": n, **{k: sum(r[k] * r["points"] for r in rows) / n for k in ("coverage_95", "nlpd")}}


def _per_car(unc: dict, method: str, key: str) -> dict[str, dict]:
    """vehicle → :func:`pooled` records ``key`` over all its test scenarios."""
    out = {}
    for v, per_s in unc.get(method, {}).items():
        got = pooled([r[key] for r in per_s.values() if key in r])
        if got is not None:
            out[v] = got
    return out


def sharing_pairs(methods: ReportMethods, unc: dict, roles=(Role.FEDERATED, Role.PERSONALIZED)) -> list[tuple[str, str]]:
    """(method, its local method) for the learned methods of ``roles`` scored in ``unc`` whose local is scored too,
    in table order."""
    pairs = [(m, methods.of(m, Role.LOCAL)) for m in methods.learned_among(unc) if methods.role(m) in roles]
    return [(m, base) for m, base in pairs if base in unc]


def _dynamic(metrics: dict) -> bool:
    return metrics["settings"]["features"]["target"] == "next_accel"


def section_uncertainty(results: ExperimentResults) -> str | None:
    metrics = results.metrics
    unc = uncertainty_of(metrics)
    if not unc:
        return None
    dynamic = _dynamic(metrics)
    unit = "m/s²" if dynamic else "m/s"
    one_step = ("the next-step acceleration predicted from the recorded state at each row "
                "(y = (v[k+1] − v[k])/dt, the training pairing)" if dynamic else
                "the static prediction at every recorded leader speed (y = the recorded speed)")
    out = ["## Predictive uncertainty", "",
           f"One-step predictions: {one_step}, Gaussian predictive with noise N(μ, σ_f² + σ_ε²) from the same "
           f"capped conditioning set as the mean. NLPD in nats/point (y in {unit}); coverage = fraction of y in the "
           f"central 90 % / 95 % interval μ ± z·σ; width = mean 95 % interval width ({unit}). "
           f"Verdict on the 95 % coverage: calibrated in [{CALIBRATED[0]:.2f}, {CALIBRATED[1]:.2f}], "
           "under-confident (intervals too wide) above, over-confident (too narrow) below."]
    methods = results.methods
    if "recorded" in metrics:
        window = next((r["rollout"]["window"] for per_v in unc.values() for per_s in per_v.values()
                       for r in per_s.values() if "rollout" in r), 60)
        epistemic = (metrics.get("settings", {}).get("prior") or {}).get("residual_variance") == "epistemic"
        latent = "var r (the residual GP's full latent variance, `residual_variance = \"epistemic\"`)" if epistemic \
            else "c_r²·var r"
        out.append("Recorded data: one table per test file, its segments pooled. "
                   f"`{methods.baseline}`: the law's mean with the variance of its one-step training residual "
                   "(residual_std²); the GP methods: law + c_r·r̄ "
                   f"with variance {latent} + max(σ_ε², residual left by the scaled model on its conditioning "
                   f"set). Rollout band: the 5-95 % envelope of seeded sampled rollouts on every {window:g} s window "
                   "of the file, each started from the recorded state; *inside* = fraction of the recorded speed "
                   "within it over all windows, *band* = its mean width (m/s).")
    elif dynamic:
        out.append("Rollout band (held-out test scenarios; — where the vehicle trained on the scenario): the "
                   "5-95 % envelope of seeded sampled open-loop rollouts (each step's acceleration drawn from the "
                   "predictive); *inside* = fraction of the recorded speed trace within it, *band* = its mean "
                   "width (m/s).")
    recal = _has_recal(unc)
    if recal:
        out.append("Recalibrated (*recal.*): each (method, car)'s predictive made y = μ + s·σ·T_ν, s and ν fitted by "
                   "maximum likelihood on the standardized one-step residuals of its training-file folds (one "
                   "training file held out a fold, halves for a car with one file; ν = ∞ the Gaussian N(μ, s²σ²)); "
                   "test files never read. The raw scores are unchanged beside it; the verdict is the raw one's.")
    reliability = results.figure("uncertainty/reliability.png")
    if reliability:
        out += ["", "![reliability](figures/uncertainty/reliability.png)"]
    if results.figure("uncertainty/reliability_recalibrated.png"):
        out += ["", "![reliability, recalibrated](figures/uncertainty/reliability_recalibrated.png)"]
    head = "| method | vehicle | NLPD | cov. 90 % | cov. 95 % | width 95 % |" + (" inside | band |" if dynamic else "")
    if recal:
        head += " NLPD recal. | cov. 95 % recal. | width 95 % recal. |"
    for scenario in _scenarios(unc):
        out += ["", f"### {scenario}", "", head + " verdict |", "| --- " * (head.count("|") - 1 + 1) + "|"]
        for m in methods.order(unc):
            for v, per_s in unc[m].items():
                if scenario not in per_s:
                    continue
                r = per_s[scenario]
                o = r["one_step"]
                cells = [m, v, f"{o['nlpd']:.3f}", f"{o['coverage_90']:.3f}", f"{o['coverage_95']:.3f}",
                         f"{o['width_95']:.3g}"]
                if dynamic:
                    ro = r.get("rollout")
                    cells += [f"{ro['inside_5_95']:.3f}", f"{ro['width_5_95']:.3g}"] if ro else ["—", "—"]
                if recal:
                    q = r.get(RECAL)
                    cells += [f"{q['nlpd']:.3f}", f"{q['coverage_95']:.3f}", f"{q['width_95']:.3g}"] if q else ["—"] * 3
                out.append("| " + " | ".join(cells + [verdict(o["coverage_95"])]) + " |")
        band = results.figure(f"uncertainty/bands_{scenario}.png")
        if band:
            out += ["", f"![bands {scenario}](figures/uncertainty/bands_{scenario}.png)"]
    out += ["", "Summary (95 % coverage over every vehicle and test scenario):", ""]
    for m in methods.order(unc):
        cov = [r["one_step"]["coverage_95"] for per_s in unc[m].values() for r in per_s.values()]
        kinds = [verdict(c) for c in cov]
        tally = ", ".join(f"{kinds.count(k)} {k}" for k in VERDICTS if kinds.count(k))
        line = f"- `{m}`: coverage {min(cov):.3f}-{max(cov):.3f}; {tally} (of {len(cov)})"
        rc = [r[RECAL]["coverage_95"] for per_s in unc[m].values() for r in per_s.values() if RECAL in r]
        if rc:
            kinds = [verdict(c) for c in rc]
            tally = ", ".join(f"{kinds.count(k)} {k}" for k in VERDICTS if kinds.count(k))
            line += f"; recalibrated {min(rc):.3f}-{max(rc):.3f}, {tally}"
        out.append(line + ".")
    fits = metrics.get("recalibration") or {}
    if fits:
        out += ["", "Recalibration fitted on the training-file folds (s = scale factor on σ, ν = degrees of freedom, "
                "∞ = Gaussian; fold cov. 95 % = the pooled fold residuals' coverage, raw → recalibrated, the latter in "
                "sample):", "", "| method | s (min-median-max) | ν (median; ∞ count) | fold cov. 95 % raw (median) | "
                "fold cov. 95 % recal. (median) |", "| --- | --- | --- | --- | --- |"]
        for m in methods.order(fits):
            f = list(fits[m].values())
            sc = [x["scale"] for x in f]
            nus = [x["nu"] for x in f if x["nu"] is not None]
            nu = f"{statistics.median(nus):g}" if nus else "∞"
            raw = statistics.median(x["folds_scores"]["raw"]["coverage_95"] for x in f)
            new = statistics.median(x["folds_scores"]["recalibrated"]["coverage_95"] for x in f)
            out.append(f"| {m} | {min(sc):.3g}-{statistics.median(sc):.3g}-{max(sc):.3g} | {nu}; "
                       f"{len(f) - len(nus)} of {len(f)} ∞ | {raw:.3f} | {new:.3f} |")
    return "\n".join(out)


def section_uncertainty_sharing(results: ExperimentResults) -> str | None:
    """Where the shared hyperparameters make a vehicle's intervals better or worse than its local model's."""
    metrics = results.metrics
    unc = uncertainty_of(metrics)
    pairs = sharing_pairs(results.methods, unc)
    if not pairs:
        return None
    lines, tally = [], {"better": 0, "worse": 0, "about equal": 0}
    for m, base in pairs:
        for v in unc[m]:
            parts = []
            for s in sorted(unc[m][v]):
                if s not in unc[base].get(v, {}):
                    continue
                a, b = unc[m][v][s]["one_step"], unc[base][v][s]["one_step"]
                d = a["nlpd"] - b["nlpd"]
                word = "better" if d < -TIE else "worse" if d > TIE else "about equal"
                tally[word] += 1
                parts.append(f"`{s}` {word} (NLPD {a['nlpd']:.3f} vs {b['nlpd']:.3f}, Δ {d:+.3f}; "
                             f"cov. 95 % {a['coverage_95']:.3f} vs {b['coverage_95']:.3f}, {verdict(a['coverage_95'])})")
            if parts:
                lines.append(f"- `{m}` vs `{base}`, {v}: " + "; ".join(parts) + ".")
    total = sum(tally.values())
    out = ["## Sharing vs the local model's intervals", "",
           "Per vehicle and test scenario: NLPD (lower is better; a proper score of the whole predictive) and "
           "95 % coverage of each sharing method against the local model of its GP family "
           f"(`local` for the zero-mean GP, `local_mean` for the linear mean); |ΔNLPD| < {TIE} nats/point counts "
           f"as about equal. Over the {total} comparisons sharing made the intervals better in {tally['better']}, "
           f"worse in {tally['worse']} and about equal in {tally['about equal']}.", ""]
    return "\n".join(out + lines)


def section_uncertainty_targets(results: ExperimentResults) -> str | None:
    """What a well-calibrated `personalized*` should show: 95 % coverage in [0.90, 0.98] for every vehicle,
    NLPD ≤ local's for the median vehicle, held-out rollout bands ≥ 80 % inside (dynamic)."""
    metrics = results.metrics
    unc = uncertainty_of(metrics)
    local_of = dict(sharing_pairs(results.methods, unc, (Role.PERSONALIZED,)))
    methods = list(local_of)
    if not methods:
        return None
    dynamic = _dynamic(metrics)
    out = ["## Expected behaviour of the predictive uncertainty", "",
           f"Expected of `{methods[0]}*`: 95 % coverage in [{CALIBRATED[0]:.2f}, {CALIBRATED[1]:.2f}] for every vehicle; "
           "median over vehicles of NLPD − NLPD(local of the same family) ≤ 0"
           + (f"; on held-out tests ≥ {ROLLOUT_TARGET:.0%} of the recorded speed inside the rollout band." if dynamic else "."),
           "", "| scenario | method | cov. 95 % (min-max) | in band | median ΔNLPD | NLPD ≤ local | rollout inside (min) | holds |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    recal = _has_recal(unc)
    for s in _scenarios(unc):
        for m in methods:
            vehicles = [v for v in unc[m] if s in unc[m][v] and s in unc[local_of[m]].get(v, {})]
            if not vehicles:
                continue
            cov = [unc[m][v][s]["one_step"]["coverage_95"] for v in vehicles]
            ok_cov = all(CALIBRATED[0] <= c <= CALIBRATED[1] for c in cov)
            dn = statistics.median(unc[m][v][s]["one_step"]["nlpd"] - unc[local_of[m]][v][s]["one_step"]["nlpd"]
                                   for v in vehicles)
            held = [v for v in vehicles if _held_out(metrics, v, s)]
            inside = [unc[m][v][s]["rollout"]["inside_5_95"] for v in held if "rollout" in unc[m][v][s]]
            ok_roll = not inside or min(inside) >= ROLLOUT_TARGET
            roll = f"{min(inside):.3f}" if inside else ("— (in-sample)" if dynamic else "—")
            met = ok_cov and dn <= 0 and ok_roll
            out.append(f"| {s} | {m} | {min(cov):.3f}-{max(cov):.3f} | {'yes' if ok_cov else 'no'} | {dn:+.3f} | "
                       f"{'yes' if dn <= 0 else 'no'} | {roll} | {'**yes**' if met else 'no'} |")
            if recal:
                out.append(_recal_target_row(unc, s, m, local_of[m], vehicles))
    if recal:
        out += ["", "Per car, its test files pooled (point-weighted), \"every vehicle\" read per car: 95 % coverage in "
                "band and the median ΔNLPD vs the local model of the same family, each side scored raw or both "
                "recalibrated (coverage and NLPD only; the rollout bands are not recalibrated).", "",
                "| method | scores | cars in band | cov. 95 % (min-max) | out of band | median ΔNLPD | holds |",
                "| --- | --- | --- | --- | --- | --- | --- |"]
        for m in methods:
            for label, key in (("raw", "one_step"), ("recalibrated", RECAL)):
                own, base = _per_car(unc, m, key), _per_car(unc, local_of[m], key)
                cars = sorted(v for v in own if v in base)
                if not cars:
                    continue
                cov = {v: own[v]["coverage_95"] for v in cars}
                bad = [f"{v} {c:.3f}" for v, c in cov.items() if not CALIBRATED[0] <= c <= CALIBRATED[1]]
                dn = statistics.median(own[v]["nlpd"] - base[v]["nlpd"] for v in cars)
                met = not bad and dn <= 0
                out.append(f"| {m} | {label} | {len(cars) - len(bad)} / {len(cars)} | {min(cov.values()):.3f}-"
                           f"{max(cov.values()):.3f} | {', '.join(bad) or '—'} | {dn:+.3f} | "
                           f"{'**yes**' if met else 'no'} |")
    return "\n".join(out)


def _recal_target_row(unc: dict, s: str, m: str, local: str, vehicles: list[str]) -> str:
    """The expectations row of ``m`` on ``s`` with both sides recalibrated (ΔNLPD vs the recalibrated ``local``)."""
    got = [v for v in vehicles if RECAL in unc[m][v][s] and RECAL in unc[local][v][s]]
    if not got:
        return f"| {s} | {m} (recalibrated) | — | — | — | — | — | — |"
    cov = [unc[m][v][s][RECAL]["coverage_95"] for v in got]
    ok = all(CALIBRATED[0] <= c <= CALIBRATED[1] for c in cov)
    dn = statistics.median(unc[m][v][s][RECAL]["nlpd"] - unc[local][v][s][RECAL]["nlpd"] for v in got)
    return (f"| {s} | {m} (recalibrated) | {min(cov):.3f}-{max(cov):.3f} | {'yes' if ok else 'no'} | {dn:+.3f} | "
            f"{'yes' if dn <= 0 else 'no'} | — | {'**yes**' if ok and dn <= 0 else 'no'} |")
