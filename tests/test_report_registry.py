"""The report, its figures and the results page place every method by its spec, never by its name.

A user's methods are registered here (a ridge family beside the GP, with a strategy of its own, and a GP
personalized through that strategy) and written into small results folders with a method no registry holds
(a plug-in not loaded while an old folder is read). Each table and figure list must hold the user's methods
where their role puts them, each drawn in a style of its own; the unregistered one is in every table,
drawn grey, with no role. ``python -m federated docs`` and a report rendered in a fresh process read the
user's specs from metrics.json ``settings.methods`` without the user's module.
"""
from __future__ import annotations

import json
import os
import random
import subprocess
import sys

import pytest

from conftest import REPO
from federated import registry
from federated.report import results_page
from federated.report.document import SECTIONS
from federated.report.results import ExperimentResults
from federated.report.ties import at_most

#: the user's methods: a family of its own (ridge) with a strategy of its own, and the GP through that strategy
USER = {"ridge": ("ridge", "local", "none"), "ridge_fedmedian": ("ridge", "fedmedian", "none"),
        "ridge_personal": ("ridge", "fedmedian", "eq8"), "federated_median": ("gp", "fedmedian", "none"),
        "personalized_median": ("gp", "fedmedian", "eq8")}
BUILT_IN = ("local", "local_mean", "pooled", "federated", "personalized", "personalized_mean")
UNKNOWN = "mystery"  # in the results, in no table
SCENARIO = "oscillation"
VEHICLES = {"a1": "aggressive", "p1": "passive", "v1_cruise": "aggressive"}


@pytest.fixture
def user_methods(monkeypatch):
    """The user's methods registered for one test (the registry's table as it was afterwards)."""
    monkeypatch.setattr(registry, "_METHODS", dict(registry._METHODS))
    for name, (family, sharing, personal) in USER.items():
        registry.register_method(name, family, sharing, personal)
    return list(USER)


def _one_step(rng) -> dict:
    cov = rng.uniform(0.85, 0.99)
    return {"points": 40, "nlpd": rng.uniform(-2.0, 1.0), "coverage_90": cov - 0.04, "coverage_95": cov,
            "width_90": 0.5, "width_95": 0.6, "reliability": {"0.5": cov - 0.3, "0.9": cov - 0.04, "0.95": cov}}


def _novelty(rng) -> dict:
    part = {"points": 20, "coverage_95": rng.uniform(0.7, 0.99), "nlpd": rng.uniform(-1.0, 2.0)}
    return {"familiar": dict(part), "novel": {**part, "coverage_95": rng.uniform(0.5, 0.99)}, "novel_fraction": 0.5,
            "threshold": 1.5}


FEDERATED = {"rounds": 2, "local_steps": 3, "batch_size": 32, "optimizer": "adam", "lr": 0.01, "omega": 1.0,
             "personalization_steps": 3, "seed": 0, "runner": "inprocess"}
FEATURES = {"preset": "dynamic", "target": "next_accel", "inputs": ["gap", "dv", "speed"], "centers": [0, 0, 0],
            "scales": [1, 1, 1]}


def _settings(methods, vehicles: dict) -> dict:
    """metrics.json ``settings`` as training writes it."""
    return {"model": {"methods": methods, "preset": "dynamic", "cond_cap": 64}, "federated": FEDERATED,
            "features": FEATURES, "averaged": "log-hyperparameters", "step_length": 0.1, "vehicles": vehicles}


def _specs(names) -> dict:
    return {m: {"family": f, "sharing": s, "personalization": p, "options": {}} for m, (f, s, p) in USER.items()
            if m in names}


def simulated(root, record_specs: bool = False) -> dict:
    """A simulated experiment's results folder (metrics.json, replay.json) with the built-in, the user's and an
    unregistered method; ``record_specs``: metrics.json records the user's specs, as training with [plugins] does."""
    rng = random.Random(7)
    methods = [*BUILT_IN, *USER, UNKNOWN]
    rmse = {m: {v: {SCENARIO: rng.uniform(0.05, 1.0)} for v in VEHICLES} for m in methods}
    unc = {m: {v: {SCENARIO: {"one_step": _one_step(rng), "novelty": _novelty(rng),
                              "rollout": {"samples": 8, "inside_5_95": rng.uniform(0.6, 1.0), "width_5_95": 0.4}}}
               for v in VEHICLES} for m in methods}
    settings = {**_settings(methods, {v: {"class": c, "train": ["cruise"], "test": [SCENARIO]} for v, c in VEHICLES.items()}),
                "report": {"paper_claims": "knowledge_sharing"}}
    if record_specs:
        settings["methods"] = _specs(methods)
    metrics = {"experiment": "sim_user", "rmse": rmse, "uncertainty": unc, "settings": settings,
               "num_examples": {v: 100 for v in VEHICLES}}
    run = {"gap_rmse": 0.5, "min_gap": 3.0, "min_ttc": 5.0, "collisions": 0, "max_abs_jerk": 1.0}
    replay = {"experiment": "sim_user", "preset": "dynamic", "inputs": ["gap", "dv", "speed"], "methods": methods,
              "vehicles": {v: {"class": c, "train": ["cruise"]} for v, c in VEHICLES.items()}, "scenarios": [SCENARIO],
              "replay": {m: {v: {SCENARIO: {**run, "speed_rmse": rng.uniform(0.05, 0.5)}} for v in VEHICLES}
                         for m in methods},
              "true": {v: {SCENARIO: dict(run)} for v in VEHICLES},
              "string_stability": {"scenario": SCENARIO, "tolerance": 0.05, "platoon_size": 8, "settle": 10.0,
                                   "tail": 60.0, "classes": {}, "learned": {}}}
    exp = root / "sim_user"
    exp.mkdir(parents=True)
    (exp / "metrics.json").write_text(json.dumps(metrics))
    (exp / "replay.json").write_text(json.dumps(replay))
    return metrics


def recorded(root, record_specs: bool = False) -> dict:
    """A recorded experiment's results folder (one file per car: the one-file checks too) with the baseline law,
    the fleet law's methods, the GP's, the user's and an unregistered method."""
    rng = random.Random(11)
    cars = ("CAR_A", "CAR_B", "CAR_C")
    learned = [*BUILT_IN, *USER, UNKNOWN]
    methods = ["calibrated", *registry.FLAG_METHODS["fleet_law"], *learned]

    def entry():
        speed = rng.uniform(0.2, 0.8)
        return {"speed_rmse_windows": speed, "gap_rmse_windows": 2.0, "crashes_windows": 0, "windows": 3,
                "speed_rmse_whole": speed, "gap_rmse_whole": 3.0, "crashes_whole": 0}

    settings = {**_settings(learned, {c: {"class": "recorded", "train": ["f0"], "test": ["f1"]} for c in cars}),
                "prior": {"prior": "calibrated", "fleet_law": True, "residual_scale": "per_car"}}
    if record_specs:
        settings["methods"] = _specs(learned)
    metrics = {"experiment": "cars_onefile", "recorded": {m: {c: {"f1": entry()} for c in cars} for m in methods},
               "rmse": {m: {c: {"f1": rng.uniform(0.2, 0.8)} for c in cars} for m in methods},
               "uncertainty": {m: {c: {"f1": {"one_step": _one_step(rng)}} for c in cars} for m in methods},
               "settings": settings, "num_examples": {c: 600 for c in cars}}
    exp = root / "cars_onefile"
    exp.mkdir(parents=True)
    (exp / "metrics.json").write_text(json.dumps(metrics))
    return metrics


def sections_of(exp) -> dict[str, str]:
    """{section function name: its markdown} of every section the folder has."""
    results = ExperimentResults(exp)
    return {s.__name__: text for s in SECTIONS if (text := s(results))}


def test_every_table_of_a_simulated_report_holds_the_users_methods_where_their_roles_put_them(tmp_path, user_methods):
    metrics = simulated(tmp_path)
    got = sections_of(tmp_path / "sim_user")
    everything = [*BUILT_IN, *USER, UNKNOWN]
    for m in everything:  # the tables of every method, the unregistered one too
        assert f"| {m} | " in got["section_rmse"], m
        assert f"| {m} | a1 |" in got["section_uncertainty"], m
        assert f"- `{m}`: coverage" in got["section_uncertainty"], m
        assert f"| {m} | v1_cruise | " in got["section_replay"], m
        assert f"| {m} | " in got["section_paper"], m
    # the paper's claims are about the GP's personalized and federated methods against its local one: the user's
    # GP through FedMedian is checked, the ridge family is not, and each row is the one the numbers give
    exp1 = got["section_targets"]
    rmse = metrics["rmse"]
    for m in ("federated", "personalized", "federated_median", "personalized_median"):
        worse = [v for v in VEHICLES if not at_most(rmse[m][v][SCENARIO], rmse["local"][v][SCENARIO])]
        ratio = rmse["local"]["v1_cruise"][SCENARIO] / rmse[m]["v1_cruise"][SCENARIO]
        assert f"| {m} | {'yes' if not worse else 'no: ' + ', '.join(worse)} | {ratio:.3g}× |" in exp1, m
    assert "| ridge_personal |" not in exp1 and f"| {UNKNOWN} |" not in exp1
    # the paper's Table 1 beside the GP's pooled and personalized methods, the user's GP included
    for line in got["section_paper"].splitlines():
        if line.startswith(("| pooled |", "| personalized |", "| personalized_mean |", "| personalized_median |")):
            assert line.endswith(("| 0.530 | 2.460 |", "| 0.120 | 0.220 |")), line
        elif line.startswith(("| ridge", f"| {UNKNOWN}", "| local", "| federated")):
            assert line.endswith("| — | — |"), line
    # each sharing method against the local method of its family: ridge_personal's is ridge
    sharing = got["section_uncertainty_sharing"]
    for m, base in (("ridge_personal", "ridge"), ("ridge_fedmedian", "ridge"), ("personalized_median", "local"),
                    ("personalized_mean", "local_mean"), ("federated", "local")):
        assert f"- `{m}` vs `{base}`, a1:" in sharing, m
    assert f"`{UNKNOWN}` vs" not in sharing
    expected = got["section_uncertainty_targets"]
    for m in ("personalized", "personalized_mean", "ridge_personal", "personalized_median"):
        assert f"| {SCENARIO} | {m} | " in expected, m
    # the novelty table: every method; its per-vehicle columns: the GP's headline, the user's personalized GP too
    novelty = got["section_novelty"]
    for m in everything:
        assert f"| {m} | " in novelty, m
    head = next(line for line in novelty.splitlines() if line.startswith("| vehicle | scenario |"))
    assert head.endswith("| local | pooled | federated | personalized | personalized_mean | personalized_median |")
    # the closed-loop checks of the best personalized method consider every personalized method
    replay = json.loads((tmp_path / "sim_user" / "replay.json").read_text())
    worst = {m: max(r[SCENARIO]["speed_rmse"] for r in replay["replay"][m].values())
             for m in ("personalized", "personalized_mean", "ridge_personal", "personalized_median")}
    best = min(worst, key=worst.get)
    assert f"### Closed-loop checks: best personalized method `{best}`" in got["section_replay"]


def test_every_check_of_a_recorded_report_holds_the_users_personalized_method(tmp_path, user_methods):
    recorded(tmp_path)
    got = sections_of(tmp_path / "cars_onefile")
    everything = ["calibrated", *registry.FLAG_METHODS["fleet_law"], *BUILT_IN, *USER, UNKNOWN]
    head = next(line for line in got["section_recorded_scores"].splitlines() if line.startswith("| car |"))
    assert head == "| car | " + " | ".join(registry.ordered(everything)) + " |"
    checks = got["section_recorded_targets"]
    for m in ("personalized", "personalized_mean", "ridge_personal", "personalized_median", "personalized_calibrated"):
        assert f"| `{m}` ≤ `calibrated` speed RMSE, median car |" in checks, m
        assert f"| no rollout of `{m}` crashes |" in checks, m
    assert f"`{UNKNOWN}` ≤" not in checks and "`ridge` ≤" not in checks
    # one file: each personalized method beside its family's local method and the fleet's one model (its pooled
    # method, or where the family has none its federated one)
    for m, local, fleet in (("personalized", "local", "pooled"), ("ridge_personal", "ridge", "ridge_fedmedian"),
                            ("personalized_median", "local", "pooled"),
                            ("personalized_calibrated", "calibrated", "federated_calibrated")):
        assert f"| one file: `{m}` beats `{local}` for ≥ 3 of 3 cars |" in checks, m
        assert f"| one file: `{m}` beats `{fleet}` for the median car |" in checks, m
    # the uncertainty tables: every method
    rows = [line.split(" | ")[0] for line in got["section_uncertainty"].splitlines() if line.startswith("| ")]
    assert {f"| {m}" for m in everything} <= set(rows)


def test_the_results_page_and_the_readme_hold_the_users_methods(tmp_path, user_methods):
    root = tmp_path / "results"
    simulated(root)
    recorded(root)
    runs = results_page.experiments(root)
    page = results_page.results_page(runs, root)
    for m in [*BUILT_IN, *USER, UNKNOWN, "calibrated"]:
        assert f"| `{m}` | " in page, m
    head = results_page.readme_table(runs).splitlines()[0]
    # the README's columns: the GP's first method of each role, then its personalized methods, the user's too
    assert head == ("| experiment | kind | vehicles | `local` | `pooled` | `federated` | `personalized` | "
                    "`personalized_mean` | `personalized_median` | best | replay: runs with a collision |")


def test_a_report_rendered_without_the_users_module_reads_their_specs_from_metrics_json(tmp_path):
    """A fresh process, no plug-in imported: ``python -m federated docs`` and the report place the user's methods
    by the specs metrics.json records; the method without a spec is in the tables, without a role."""
    root = tmp_path / "results"
    simulated(root, record_specs=True)
    recorded(root, record_specs=True)
    out, readme = tmp_path / "results.md", tmp_path / "README.md"
    readme.write_text(f"# x\n{results_page.BEGIN}\n{results_page.END}\n")
    env = {**os.environ, "DRIVEFED_RESULTS": str(root)}
    done = subprocess.run([sys.executable, "-m", "federated", "docs", "--out", str(out), "--readme", str(readme)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "`personalized_median` |" in readme.read_text().splitlines()[2]
    page = out.read_text()
    for m in [*USER, UNKNOWN]:
        assert f"| `{m}` | " in page, m
    code = ("import sys; from pathlib import Path; from federated.report.document import write_report; "
            "[write_report(Path(p)) for p in sys.argv[1:]]")
    done = subprocess.run([sys.executable, "-c", code, str(root / "sim_user"), str(root / "cars_onefile")],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    report = (root / "sim_user" / "report.md").read_text()
    assert "- `ridge_personal` vs `ridge`, a1:" in report and f"| {UNKNOWN} | a1 |" in report
    assert f"`{UNKNOWN}` vs" not in report
    report = (root / "cars_onefile" / "report.md").read_text()
    assert "| `ridge_personal` ≤ `calibrated` speed RMSE, median car |" in report
    assert "| one file: `ridge_personal` beats `ridge_fedmedian` for the median car |" in report
    assert f"| {UNKNOWN} | " in report and f"`{UNKNOWN}` ≤" not in report


def test_every_figure_list_draws_the_users_methods_each_in_a_style_of_its_own(tmp_path, user_methods):
    from federated.report import figures, uncertainty_figures
    from federated.report.roles import ReportMethods
    from federated.report.styles import NEUTRAL, style

    table = ReportMethods.of_metrics(simulated(tmp_path))
    present = [*BUILT_IN, *USER, UNKNOWN]
    drawn = figures.figure_methods(table, present)
    assert drawn["knowledge_sharing"] == ["local", "local_mean", "federated", "ridge", "ridge_fedmedian", "federated_median"]
    assert drawn["personalization"] == ["pooled", "personalized", "personalized_mean", "ridge_personal", "personalized_median"]
    bands = uncertainty_figures.band_methods(table, present)
    assert bands == ["local", "local_mean", "ridge", "pooled", "personalized", "personalized_mean", "ridge_personal",
                     "personalized_median"]
    styles = {m: style(m, table) for m in present}
    assert styles[UNKNOWN] == NEUTRAL
    assert all(styles[m] != NEUTRAL for m in present if m != UNKNOWN)
    assert len({styles[m] for m in present}) == len(present)  # no two methods drawn alike
    # the built-in methods keep the colours the figures have always had
    assert {m: tuple(styles[m]) for m in BUILT_IN} == {
        "local": ("tab:red", "-"), "local_mean": ("tab:red", ":"), "pooled": ("tab:cyan", "-"),
        "federated": ("tab:blue", "-"), "personalized": ("tab:green", "-"), "personalized_mean": ("tab:green", "--")}
    # the user's GP is the GP's colour of its role, another line; the ridge family one colour, a line per role
    assert styles["personalized_median"].colour == "tab:green" and styles["personalized_median"].linestyle != "-"
    assert len({styles[m].colour for m in ("ridge", "ridge_fedmedian", "ridge_personal")}) == 1
    assert len({styles[m].linestyle for m in ("ridge", "ridge_fedmedian", "ridge_personal")}) == 3


def test_a_rendered_figure_draws_each_method_in_its_style(tmp_path, user_methods, monkeypatch):
    """The reliability diagram, the learning curves and a recorded rollout figure: every method's line is drawn in
    the colour and line style :func:`~federated.report.styles.style` gives it (the lines read from the figure)."""
    import matplotlib.colors as mcolors
    import matplotlib.pyplot as plt
    import numpy as np

    from federated.report import fleet_figures, recorded_figures, uncertainty_figures
    from federated.report.roles import ReportMethods
    from federated.report.styles import style

    drawn = []

    def lines_of(fig) -> bytes:
        drawn.append({line.get_label(): (mcolors.to_hex(line.get_color()), line.get_linestyle())
                      for ax in fig.axes for line in ax.get_lines() if not line.get_label().startswith("_")})
        plt.close(fig)
        return b"png"

    metrics = simulated(tmp_path)
    table = ReportMethods.of_metrics(metrics)
    for module in (uncertainty_figures, fleet_figures, recorded_figures):
        monkeypatch.setattr(module, "png_bytes", lines_of)
    uncertainty_figures.reliability_figure("sim_user", metrics["uncertainty"], methods=table)
    fleet = {**metrics, "settings": {**metrics["settings"], "step_length": 0.1},
             "fleet": {"vehicle_family": {v: "fam" for v in VEHICLES}}}
    fleet_figures.learning_curve_figure(fleet)
    track = type("Track", (), {"rows": 5, "leader_speed": np.ones(5), "speed": np.ones(5), "gap": np.ones(5)})()
    run = type("Run", (), {"track": track, "speed": np.ones(5), "gap": np.ones(5)})()
    cars = ReportMethods.of_metrics(recorded(tmp_path / "cars"))
    recorded_figures.rollout_figure("CAR_A", "f1", 0.1, {m: [run] for m in ["calibrated", *USER, UNKNOWN]}, cars)

    def expect(m, methods):
        colour, ls = style(m, methods)
        return mcolors.to_hex(colour), ls

    reliability, curves, rollout = drawn
    for m in [*BUILT_IN, *USER, UNKNOWN]:
        assert reliability[m] == expect(m, table), m
        assert curves[m] == expect(m, table), m
    for m in [*USER, UNKNOWN]:
        assert rollout[m] == expect(m, cars), m
    assert rollout["calibrated"] == (mcolors.to_hex(style("calibrated", cars).colour), "--")  # the baseline law dashed
