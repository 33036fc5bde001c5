"""docs/results.md and the README's headline table, generated from every experiment's results.

``python -m federated docs [--out PAGE] [--readme README]`` (``make docs``; the last step of
``make reproduce``) reads ``$DRIVEFED_RESULTS/<exp>/metrics.json`` and ``replay.json`` (default
``results/``) of every experiment folder there. Without ``--out``/``--readme`` it rewrites the
tracked pages, docs/results.md and the README's table, only when every experiment ``make
reproduce`` runs has results there (:func:`shipped_experiments`, :func:`missing_results`), so
that they never lose the rows of experiments that were not rerun; otherwise it writes the page
of what there is to ``$DRIVEFED_RESULTS/results.md`` and says so on stderr. With ``--out`` or
``--readme`` it writes the files given, whatever the results hold. It writes

- the results page: per experiment, method × median speed RMSE on its test scenarios,
  the per-vehicle table of a small fleet, the families of a sampled fleet, the predictive
  uncertainty, the privacy sweep, and the closed-loop replay with its string-stability
  verdicts, every number read from those files;
- per traffic experiment (a ``traffic.json`` of ``python -m sim traffic``, with or without a
  metrics.json beside it): every run's traffic metrics by AV class and penetration;
- every sharing method against its local one over the experiments: a table and a heat map
  (:mod:`federated.report.baseline_comparison`, the figure beside the page);
- the README's compact table (one row per experiment), between :data:`BEGIN` and
  :data:`END`; the rest of the README is left as it is.

The headline number of a method is the median over its scored cells: a simulated
experiment's (vehicle, test scenario) speed RMSEs; a recorded experiment's cars (60 s
window speed RMSE, each car's test files pooled, :func:`recorded_sections.car_score`); a
fleet's vehicles (mean over its test scenarios, :func:`learning_curves.vehicle_score`).
Nothing is retyped, so the page changes only when the results do.
"""
from __future__ import annotations

import json
import statistics
from collections.abc import Iterable
from pathlib import Path

from sim.base.atomic import write_atomic
from sim.traffic.study import describe_network, traffic_table

from federated import registry
from federated.records import verdict
from federated.report.baseline_comparison import FIGURE, Comparison, comparison, comparison_lines, heatmap_png
from federated.report.bounds_sections import bound_counts, counts_text, tau_delta_traded
from federated.report.law_parameters import law_value
from federated.report.learning_curves import vehicle_score
from federated.report.recorded_sections import car_score, scored_cars
from federated.report.replay_recorded_sections import per_car_rmse
from federated.report.results import ExperimentResults
from federated.report.roles import ReportMethods, methods_of
from federated.report.ties import RULE, best_text

BEGIN = "<!-- results:begin -->"
END = "<!-- results:end -->"
#: A simulated experiment with at most this many vehicles also gets its per-vehicle table.
SMALL_FLEET = 4
#: Under the headline table, on both pages that show it.
BEST_NOTE = (f"Median speed RMSE (m/s) over each experiment's scored cells; `best`: the method with the lowest median, "
             f"or every method tied with it ({RULE}).")


class ResultsPageError(ValueError):
    """Nothing to read, or a README without the markers (exit 2)."""


def fmt(x: float | None) -> str:
    """Three significant digits; "—" for a missing value."""
    if x is None:
        return "—"
    return f"{x:.3g}"


def experiments(root: Path) -> list[ExperimentResults]:
    """The experiment folders under ``root`` that hold a metrics.json, by name."""
    root = Path(root)
    if not root.is_dir():
        return []
    return [ExperimentResults(p) for p in sorted(root.iterdir()) if (p / "metrics.json").is_file()]


def traffic_records(root: Path) -> list[dict]:
    """The ``traffic.json`` of every experiment folder under ``root``, by folder name."""
    root = Path(root)
    if not root.is_dir():
        return []
    return [json.loads((p / "traffic.json").read_text()) for p in sorted(root.iterdir()) if (p / "traffic.json").is_file()]


def traffic_section(record: dict) -> str:
    """An experiment's traffic runs: what was simulated and the table of every run."""
    name = record["experiment"]
    lines = [f"## {name}: traffic", "", describe_network(record), "", *traffic_table(record), "",
             f"Figures: `results/{name}/traffic/`; what each metric means: [networks.md](networks.md)."]
    return "\n".join(lines)


def kind(metrics: dict) -> str:
    """"recorded" (real cars), "fleet" (a sampled ``[fleet]``) or "simulated"."""
    return "recorded" if "recorded" in metrics else "fleet" if "fleet" in metrics else "simulated"


def headline_cells(metrics: dict) -> dict[str, list[float]]:
    """{method: the scores its headline median is taken over} (see the module docstring)."""
    out: dict[str, list[float]] = {}
    k = kind(metrics)
    methods = methods_of(metrics)
    if k == "recorded":
        cars = scored_cars(metrics)
        for m in methods.order(metrics["recorded"]):
            scores = [car_score(metrics, m, c, "windows") for c in cars]
            out[m] = [s[0] for s in scores if s is not None]
    else:
        for m in methods.order(metrics.get("rmse", {})):
            per_vehicle = metrics["rmse"][m]
            if k == "fleet":
                out[m] = [vehicle_score(s) for s in per_vehicle.values() if s]
            else:
                out[m] = [x for s in per_vehicle.values() for x in s.values()]
    return {m: xs for m, xs in out.items() if xs}


def headline(metrics: dict) -> dict[str, float]:
    """{method: median headline speed RMSE (m/s)}."""
    return {m: statistics.median(xs) for m, xs in headline_cells(metrics).items()}


def _vehicles(metrics: dict) -> list[str]:
    return sorted(metrics.get("settings", {}).get("vehicles", {})) or sorted(metrics.get("num_examples", {}))


def _scenarios(metrics: dict) -> list[str]:
    return sorted({s for per_v in metrics.get("rmse", {}).values() for per_s in per_v.values() for s in per_s})


def _table(head: list[str], rows: Iterable[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]


# --- replay -----------------------------------------------------------------------------------------


def replay_headline(replay: dict, methods: ReportMethods | None = None
                    ) -> dict[str, tuple[float | None, float | None, int, int, int]]:
    """{method: (median closed-loop speed RMSE, median gap RMSE, runs with a collision, runs completed, runs not
    completed)} of replay.json, in the order of ``methods``' table; a run that did not complete (its ``error``) is
    in no other count."""
    out = {}
    recorded = replay.get("kind") == "recorded"
    for m in (methods or ReportMethods()).order(replay.get("replay", {})):
        runs = [r for per_v in replay["replay"][m].values() for r in per_v.values()]
        ok = [r for r in runs if "error" not in r]
        if recorded:
            pairs = list(per_car_rmse(replay, m, "windows").values())
            speeds, gaps = [sp for sp, _ in pairs], [gp for _, gp in pairs]
        else:
            speeds = [r["speed_rmse"] for r in ok if r.get("speed_rmse") is not None]
            gaps = [r["gap_rmse"] for r in ok if r.get("gap_rmse") is not None]
        crashed = sum(1 for r in ok if r.get("collisions", 0) > 0)
        out[m] = (statistics.median(speeds) if speeds else None, statistics.median(gaps) if gaps else None,
                  crashed, len(ok), len(runs) - len(ok))
    return out


def collision_cell(crashed: int, completed: int, not_run: int) -> str:
    """``3 / 32`` runs with a collision of the runs completed, ``, 1 not run`` when some did not complete."""
    return f"{crashed} / {completed}" + (f", {not_run} not run" if not_run else "")


def _replay_lines(replay: dict, methods: ReportMethods) -> list[str]:
    rows = []
    for m, (speed, gap, crashed, n, missing) in replay_headline(replay, methods).items():
        rows.append([f"`{m}`", fmt(speed), fmt(gap), collision_cell(crashed, n, missing)])
    what = ("60 s windows from the recorded state, each car's test files pooled" if replay.get("kind") == "recorded"
            else "every (vehicle, test scenario)")
    out = ["", "Closed loop in SUMO (replay.json; median over " + what + "; a run that did not complete is not run, "
           "in no count; report.md gives its reason):", ""]
    out += _table(["method", "speed RMSE (m/s)", "gap RMSE (m)", "runs with a collision"], rows)
    true_runs = [r for per_v in replay.get("true", {}).values() for r in per_v.values()]
    if true_runs and replay.get("kind") != "recorded":
        crashed = sum(1 for r in true_runs if r.get("collisions", 0) > 0)
        out += ["", f"The true controllers behind the same leaders: {crashed} of {len(true_runs)} runs with a collision."]
    out += _stability_lines(replay, methods)
    return out


def _verdict(flag) -> str:
    return "—" if flag is None else ("stable" if flag else "unstable")


def stability_summary(replay: dict, methods: ReportMethods | None = None) -> dict:
    """Of replay.json's ``string_stability``: {"reference": {name: (analytic, empirical)} (a verdict None: none, or
    its platoon did not run), "not_run": {name: reason} of the reference platoons that did not complete,
    "learned": {method: (matching, compared, not run)}}: a learned platoon is compared with its reference
    only when both ran (:func:`federated.records.agreement`)."""
    st = replay.get("string_stability") or {}
    recorded = replay.get("kind") == "recorded"
    ref = st.get("cars" if recorded else "classes", {}) or {}
    reference = {name: ((spec.get("analytic") or {}).get("string_stable"), verdict(spec.get("empirical")))
                 for name, spec in sorted(ref.items())}
    missing = {name: spec["empirical"]["not_run"] for name, spec in sorted(ref.items())
               if "not_run" in (spec.get("empirical") or {})}
    key = "matches_calibrated" if recorded else "matches_true"
    learned = {}
    for m in (methods or ReportMethods()).order(st.get("learned", {})):
        entries = list(st["learned"][m].values())
        flags = [e.get(key) for e in entries if e.get(key) is not None]
        learned[m] = (sum(bool(f) for f in flags), len(flags), sum(1 for e in entries if "not_run" in e))
    return {"reference": reference, "not_run": missing, "learned": learned}


def _stability_lines(replay: dict, methods: ReportMethods) -> list[str]:
    summary = stability_summary(replay, methods)
    if not summary["reference"] and not summary["learned"]:
        return []
    recorded = replay.get("kind") == "recorded"
    missing = summary["not_run"]
    out = ["", "String stability (an 8-follower platoon" + (", and the analytic peak gain" if summary["reference"] else "")
           + "; a platoon that did not complete is not run and in no count):", ""]
    if summary["reference"]:
        rows = [[f"`{name}`", _verdict(a), f"not run: {missing[name]}" if name in missing else _verdict(e)]
                for name, (a, e) in summary["reference"].items()]
        if recorded:
            n = len(rows)
            ran = n - len(missing)
            ua = sum(1 for a, _ in summary["reference"].values() if a is False)
            ue = sum(1 for _, e in summary["reference"].values() if e is False)
            out += [f"Calibrated laws of the {n} cars: analytically string-unstable {ua} of {n}, "
                    f"empirically {ue} of {ran}" + (f" ({len(missing)} not run: "
                                                    + "; ".join(f"`{c}`: {r}" for c, r in missing.items()) + ")"
                                                    if missing else "") + ".", ""]
        else:
            out += _table(["true class", "analytic", "empirical platoon"], rows) + [""]
    if summary["learned"]:
        ref = "its car's calibrated law" if recorded else "its true class"
        rows = [[f"`{m}`", f"{k} / {n}" + (f" ({gone} not run)" if gone else "")]
                for m, (k, n, gone) in summary["learned"].items()]
        out += _table(["method", f"verdict = {ref}'s (platoons that both ran)"], rows)
    return out


# --- other sections ---------------------------------------------------------------------------------


def uncertainty_summary(metrics: dict) -> dict[str, tuple[float, float]]:
    """{method: (median 95 % coverage, median NLPD)} over every one-step record of metrics.json ``uncertainty``."""
    out = {}
    unc = metrics.get("uncertainty") or {}
    for m in methods_of(metrics).order(unc):
        recs = [r["one_step"] for per_v in unc[m].values() for r in per_v.values() if "one_step" in r]
        if recs:
            out[m] = (statistics.median(r["coverage_95"] for r in recs), statistics.median(r["nlpd"] for r in recs))
    return out


def _leaves(tree) -> list[float]:
    if isinstance(tree, dict):
        return [x for v in tree.values() for x in _leaves(v)]
    if isinstance(tree, list):
        return [x for v in tree for x in _leaves(v)]
    return [float(tree)] if isinstance(tree, (int, float)) and not isinstance(tree, bool) else []


def _privacy_lines(metrics: dict) -> list[str]:
    sweep = (metrics.get("privacy") or {}).get("sweep") or {}
    levels = sweep.get("levels")
    if not levels:
        return []
    methods = methods_of(metrics).order(levels[0].get("rmse", {}))
    plain = sweep.get("non_private", {})
    vehicles = _vehicles(metrics)
    per_vehicle = kind(metrics) == "simulated" and len(vehicles) <= SMALL_FLEET
    # columns: (method, vehicle) for a small fleet (the vehicle's mean over its tests), else the method's median
    cols = [(m, v) for m in methods for v in vehicles] if per_vehicle else [(m, None) for m in methods]

    def cell(tree: dict, m: str, v: str | None) -> str:
        xs = _leaves((tree.get(m) or {}).get(v, {}) if v else tree.get(m, {}))
        return fmt(statistics.mean(xs) if v else statistics.median(xs)) if xs else "—"

    rows = [["none", "∞"] + [cell(plain, m, v) for m, v in cols]]
    for lv in sorted(levels, key=lambda lv: -lv["epsilon"]):
        rows.append([f"{lv['noise_multiplier']:g}", fmt(lv["epsilon"])] + [cell(lv["rmse"], m, v) for m, v in cols])
    what = "each vehicle's speed RMSE, mean over its tests" if per_vehicle else "median speed RMSE over every vehicle and test"
    head = ["z", "ε"] + [f"`{m}` {v}" if v else f"`{m}`" for m, v in cols]
    return ["", f"Differential privacy (DP-FedAvg sweep, δ = 1e-5; {what}, mean over noise seeds):", ""] + _table(head, rows)


def _fleet_lines(metrics: dict) -> list[str]:
    family_of = metrics["fleet"]["vehicle_family"]
    families = sorted(set(family_of.values()))
    methods = methods_of(metrics).order(metrics.get("rmse", {}))
    rows = []
    for fam in families:
        vs = [v for v, f in family_of.items() if f == fam]
        cells = []
        for m in methods:
            xs = [vehicle_score(metrics["rmse"][m][v]) for v in vs if metrics["rmse"][m].get(v)]
            cells.append(fmt(statistics.median(xs)) if xs else "—")
        rows.append([f"`{fam}` ({len(vs)})"] + cells)
    return ["", "Per family (vehicles), median over its vehicles:", ""] + _table(["family"] + [f"`{m}`" for m in methods], rows)


def _per_vehicle_lines(metrics: dict) -> list[str]:
    vehicles = _vehicles(metrics)
    out = []
    for s in _scenarios(metrics):
        rows = []
        for m in methods_of(metrics).order(metrics["rmse"]):
            rows.append([f"`{m}`"] + [fmt(metrics["rmse"][m].get(v, {}).get(s)) for v in vehicles])
        out += ["", f"Per vehicle, test scenario `{s}`:", ""] + _table(["method"] + [f"`{v}`" for v in vehicles], rows)
    return out


def _describe(metrics: dict) -> str:
    k = kind(metrics)
    if k == "recorded":
        cars = scored_cars(metrics)
        files = sorted({f for per_c in metrics["recorded"].get(methods_of(metrics).baseline, {}).values() for f in per_c})
        return (f"Recorded production-ACC cars: {len(cars)} cars, {len(files)} held-out test files; open-loop "
                "rollouts along the recorded leader, 60 s windows from the recorded state.")
    n = len(_vehicles(metrics))
    scen = ", ".join(f"`{s}`" for s in _scenarios(metrics)) or "none"
    preset = metrics.get("settings", {}).get("features", {}).get("preset", "?")
    what = "A sampled fleet" if k == "fleet" else "Simulated in SUMO"
    return f"{what}: {n} vehicles, `{preset}` preset; test scenarios {scen}."


def experiment_section(results: ExperimentResults) -> str:
    """The markdown of one experiment on the results page."""
    metrics = results.metrics
    name = metrics.get("experiment", results.path.name)
    out = [f"## {name}", "", _describe(metrics), ""]
    head = headline_cells(metrics)
    if not head:
        out.append("No test scenarios: the models were trained, nothing was scored.")
        return "\n".join(out + _bounds_lines(metrics))
    what = {"recorded": "cars", "fleet": "vehicles (each its mean over test scenarios)",
            "simulated": "(vehicle, test scenario)"}[kind(metrics)]
    unc = uncertainty_summary(metrics)
    rows = []
    for m, xs in head.items():
        cov, nlpd = unc.get(m, (None, None))
        rows.append([f"`{m}`", fmt(statistics.median(xs)), fmt(min(xs)), fmt(max(xs)), fmt(cov), fmt(nlpd)])
    out += [f"Speed RMSE (m/s), median over {what}, with its range; one-step predictive uncertainty "
            "(median 95 % coverage and NLPD, nats/point):", ""]
    out += _table(["method", "median", "min", "max", "95 % coverage", "NLPD"], rows)
    out += _bounds_lines(metrics)
    if kind(metrics) == "fleet":
        out += _fleet_lines(metrics)
    elif kind(metrics) == "simulated" and len(_vehicles(metrics)) <= SMALL_FLEET:
        out += _per_vehicle_lines(metrics)
    out += _privacy_lines(metrics)
    if results.replay is not None:
        out += _replay_lines(results.replay, results.methods)
    if results.vtypes is not None:
        out += _vtype_lines(results.vtypes)
    return "\n".join(out)


def _bounds_lines(metrics: dict) -> list[str]:
    """How many law fits stopped on a bound of their box, per method (metrics.json ``calibration_bounds``)."""
    record = metrics.get("calibration_bounds")
    if not record:
        return []
    parts = [f"`{m}` {hit} of {n}" + (f" ({counts_text(counts)})" if hit else "")
             for m, (hit, n, counts) in bound_counts(record, methods_of(metrics)).items()]
    base = methods_of(metrics).baseline
    traded = [car for car in sorted(record["training_speeds"]) if tau_delta_traded(record, car, base)]
    out = ["", "Law fits with a parameter on a bound of their box (the number is the bound, not the car's): "
           + "; ".join(parts) + "."]
    if traded:
        out[-1] += (f" On {len(traded)} of {len(record['training_speeds'])} cars the `{base}` fit put τ* or δ* on a "
                    "bound: their data fix the desired gap τ*·v̄ + δ* at their mean speed v̄, not τ* and δ* apart "
                    "(each car's numbers: the *Law fits on a bound* section of report.md).")
    return out


def _vtype_lines(vtypes: dict) -> list[str]:
    """The exported SUMO vTypes against the law (vtypes.json of ``python -m sim export-vtypes``)."""
    cars = vtypes.get("cars", {})
    rows = [[f"`{car}`", fmt(c["lag_free"]["speed_rmse"]), fmt(c["as_calibrated"]["speed_rmse"]),
             law_value("actuator_lag", c["actuator_lag"])] for car, c in sorted(cars.items())]
    return ["", "Each car as a SUMO ACC vType (`python -m sim export-vtypes`, vtypes.add.xml): speed RMSE (m/s) "
            "of SUMO's ACC with it behind the car's recorded test leader, against the lag-free law (what the vType "
            "holds) and the law as calibrated (the actuator lag τ_a, s, is what SUMO's ACC cannot hold):", ""] + _table(
        ["car", "vs lag-free law", "vs calibrated law", "τ_a"], rows)


def bench_ratios(tree, prefix: str = "") -> list[tuple[str, float]]:
    """(key path, value) of every number under a key naming a ratio (not the stated threshold)."""
    out = []
    if isinstance(tree, dict):
        for k, v in tree.items():
            path = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                if "ratio" in str(k) and "target" not in str(k):
                    out.append((path, float(v)))
            else:
                out += bench_ratios(v, path)
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out += bench_ratios(v, f"{prefix}[{i}]")
    return out


def bench_lines(root: Path) -> list[str]:
    """The ratios of ``<root>/bench/*.json`` (``make bench``), if any."""
    files = sorted((Path(root) / "bench").glob("*.json")) if (Path(root) / "bench").is_dir() else []
    rows = []
    for f in files:
        try:
            ratios = bench_ratios(json.loads(f.read_text()))
        except ValueError:
            continue
        rows += [[f"`{f.name}`", f"`{k}`", fmt(v)] for k, v in ratios]
    if not rows:
        return []
    return ["## Benchmarks", "", "The ratios of the last `make bench` (`results/bench/*.json`); what each measures: "
            "[benchmarks.md](benchmarks.md).", ""] + _table(["file", "ratio", "value"], rows)


def readme_methods(runs: list[ExperimentResults]) -> list[str]:
    """The README table's method columns: the paper family's headline methods (:meth:`ReportMethods.headline`)
    among the registry's default methods and those an experiment trained (one it did not train shows "—"; a
    registered method no experiment trained has no column), the personalized-FL baselines left to the page's
    comparison section (:mod:`federated.report.baseline_comparison`)."""
    table = ReportMethods.of_pages(r.methods for r in runs)
    trained = {m for r in runs for m in headline(r.metrics)} - set(registry.BASELINE_METHODS)
    return table.headline([m for m in table.specs if m in trained or m in registry.DEFAULT_METHODS])


def readme_table(runs: list[ExperimentResults]) -> str:
    """The README's headline table, one row per experiment, and what its `best` means (between the markers)."""
    rows = []
    columns = readme_methods(runs)
    for r in runs:
        metrics = r.metrics
        med = headline(metrics)
        replay = "—"
        if r.replay is not None:
            rh = replay_headline(r.replay, r.methods)
            replay = collision_cell(*(sum(v[i] for v in rh.values()) for i in (2, 3, 4)))
        rows.append([f"`{metrics.get('experiment', r.path.name)}`", kind(metrics), str(len(_vehicles(metrics)) or len(scored_cars(metrics)))]
                    + [fmt(med.get(m)) for m in columns]
                    + [best_text(med, fmt), replay])
    head = ["experiment", "kind", "vehicles"] + [f"`{m}`" for m in columns] + ["best", "replay: runs with a collision"]
    return "\n".join(_table(head, rows) + ["", BEST_NOTE])


def results_page(runs: list[ExperimentResults], root: Path | None = None, comp: Comparison | None = None) -> str:
    """The markdown of docs/results.md (``comp``: the runs' :func:`comparison`, when the caller has it already)."""
    intro = ["# Results", "",
             "Generated by `python -m federated docs` (`make docs`, the last step of `make reproduce`) from every "
             "`results/<experiment>/metrics.json` and `replay.json`; do not edit by hand. Speed RMSE in m/s; "
             "how each experiment is set up and what its numbers mean: [experiments.md](experiments.md). "
             "Each experiment's full report (every table, the federation rounds, figures) is "
             "`results/<experiment>/report.md`.", ""]
    out = intro + readme_table(runs).splitlines() + [""]
    lines = comparison_lines(comparison(runs, headline) if comp is None else comp, fmt)
    if lines:
        out += lines + [""]
    for r in runs:
        out += [experiment_section(r), ""]
    if root is not None:
        for record in traffic_records(root):
            out += [traffic_section(record), ""]
        out += bench_lines(root)
    return "\n".join(out).rstrip() + "\n"


def replace_between_markers(text: str, body: str, where: str = "README.md") -> str:
    """``text`` with what lies between :data:`BEGIN` and :data:`END` replaced by ``body``."""
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        raise ResultsPageError(f"{where}: no {BEGIN} ... {END} markers to put the results table between")
    return text[: start + len(BEGIN)] + "\n" + body.rstrip("\n") + "\n" + text[end:]


def shipped_experiments(scenarios: Path) -> list[str]:
    """The experiments ``make reproduce`` runs by default, by name: the stem of every ``scenarios/*.toml`` and of
    every traffic experiment ``scenarios/networks/exp*.toml``."""
    scenarios = Path(scenarios)
    return sorted(p.stem for p in [*scenarios.glob("*.toml"), *(scenarios / "networks").glob("exp*.toml")])


def missing_results(root: Path, names: Iterable[str]) -> list[str]:
    """The experiments of ``names`` without results under ``root`` (neither a metrics.json nor a traffic.json)."""
    root = Path(root)
    return [n for n in names if not ((root / n / "metrics.json").is_file() or (root / n / "traffic.json").is_file())]


def write_pages(root: Path, out: Path, readme: Path | None) -> list[Path]:
    """Write the results page to ``out`` and, if ``readme`` exists, its table; the paths written."""
    runs = experiments(root)
    if not runs and not traffic_records(root):
        raise ResultsPageError(f"{root}: no experiment results (no <experiment>/metrics.json); run make reproduce")
    comp = comparison(runs, headline)
    page = results_page(runs, root, comp)
    text = new = None
    if readme is not None and Path(readme).is_file():  # checked before anything is written
        text = Path(readme).read_text()
        new = replace_between_markers(text, readme_table(runs), str(readme))
    written = []
    if comp.cells:  # the page links it
        write_atomic(Path(out).parent / FIGURE, heatmap_png(comp))
        written.append(Path(out).parent / FIGURE)
    write_atomic(Path(out), page)
    written.append(Path(out))
    if new is not None:
        if new != text:
            write_atomic(Path(readme), new)
        written.append(Path(readme))
    return written
