"""What the reports may claim: law fits on a bound are flagged, runs that never happened are "not run",
differences below the resolution are ties, ``make docs`` never shrinks the tracked pages, and the
front door states one set of numbers.

Real parts: the recorded pipeline through ``python -m sim generate`` / ``python -m federated train`` on
the OpenACC excerpts, string-stability platoons in real SUMO (a law at τ* = 0.1 s, δ* = 0 is refused at
insertion, as SUMO refuses a gap below speed × step), ``python -m federated replay`` and ``docs``.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from federated.__main__ import main as federated_cli
from federated.config import load_setup
from federated.data import load_experiment
from federated.model.driver_model import load_model, save_model
from federated.model.features import make_feature_spec
from federated.model.gp.gaussian_process import GPSpec
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.kinds import fleet_law
from federated.model.kinds.physics_model import PhysicsDriverModel
from federated.replay.recorded_stability import recorded_string_stability
from federated.config import ReplaySettings
from federated.report import recorded_sections, results_page
from federated.report.fleet_law_sections import prior_text
from federated.report.law_parameters import MARK, law_value
from federated.report.replay_recorded_sections import section_recorded_stability
from federated.report.replay_sections import section_stability
from federated.report.results import ExperimentResults
from federated.report.ties import RULE, best, tied
from sim.config.experiment import VehicleClass, load_config
from sim.recorded.calibration import LOWER, PARAMS, params_of

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data" / "openacc"
DT = 0.1


def run(args: list[str], env: dict, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, env={**os.environ, **env}, capture_output=True,
                          text=True, timeout=300)


# --- law fits on a bound ----------------------------------------------------------------------------

RECORDED = f"""\
seed = 3
step_length = 0.1

[recorded]
format = "openacc"
train = ["{DATA / 'short_setting_dynamic_part26_excerpt.csv.gz'}", "{DATA / 'mixed_dynamic_part7_excerpt.csv.gz'}"]
test = []
vehicles = ["TESLA_MODELS", "TOYOTA_RAV4"]

[model]
preset = "dynamic"
inputs = ["gap", "dv", "speed", "leader_accel", "accel"]
methods = ["local"]
cond_cap = 32
prior = "calibrated"
residual_scales = [0.0]
calibration_starts = 1
setting_law = true

[federated]
rounds = 1
local_steps = 2
batch_size = 32
personalization_steps = 2
"""


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two OpenACC cars calibrated and trained through the CLI (both 60 s excerpts for training: cars near one
    speed), with the fleet prior and the law per headway setting."""
    root = tmp_path_factory.mktemp("bounds")
    config = root / "cars.toml"
    config.write_text(RECORDED)
    env = {"DRIVEFED_RESULTS": str(root / "results")}
    for cmd in (["sim", "generate"], ["federated", "train"]):
        proc = run([*cmd, str(config)], env)
        assert proc.returncode == 0, proc.stderr[-2000:]
    out = root / "results" / "cars"
    return SimpleNamespace(root=root, out=out, config=config, env=env,
                           metrics=json.loads((out / "metrics.json").read_text()))


def test_every_law_fit_reports_its_parameters_on_a_bound(trained):
    from federated.pipelines.recorded import bounds_record
    from sim.recorded.calibration import at_bounds

    record = trained.metrics["calibration_bounds"]
    lag = load_setup(trained.config).prior.calibration_lag
    assert set(record["at_bounds"]) == {"calibrated", "calibrated_setting"}  # no fleet_law: no personalized_calibrated
    assert record["bounds"]["tau"] == [LOWER[PARAMS.index("tau")], 4.0] and "k_a" not in record["bounds"]
    laws = {}
    for car in ("TESLA_MODELS", "TOYOTA_RAV4"):
        laws[car] = load_model(trained.out / "models" / "calibrated" / f"{car}.pt")
        assert record["at_bounds"]["calibrated"][car] == at_bounds(params_of(laws[car].vehicle_class), lag), car
    for car, fit in trained.metrics["setting_law"]["cars"].items():
        assert {k: v for k, v in record["at_bounds"]["calibrated_setting"][car].items()
                if not k.startswith("log_scale.")} == at_bounds(fit["theta"], lag)
    # 60 s at about one speed each: the fits trade τ* against δ* to τ*'s lower bound
    hit = [car for car, sides in record["at_bounds"]["calibrated"].items() if sides.get("tau") == "lower"]
    assert hit, record["at_bounds"]["calibrated"]
    for car in hit:
        assert trained.metrics["calibrated"][car]["tau"] == pytest.approx(LOWER[PARAMS.index("tau")], abs=1e-5)
    # a fit pulled toward the fleet's law (personalized_calibrated) is recorded the same way
    data = load_experiment(trained.out / "data")
    _, _, pulled = fleet_law.fleet_laws(data.vehicles, laws, DT, 1e-2, lag=lag)
    got = bounds_record({"calibrated": laws, "personalized_calibrated": pulled}, laws, None, data, lag)["at_bounds"]
    assert got["calibrated"] == record["at_bounds"]["calibrated"]
    assert got["personalized_calibrated"] == {c: at_bounds(params_of(m.vehicle_class), lag) for c, m in pulled.items()}


def test_the_training_speeds_and_the_desired_gap_they_fix(trained):
    data = load_experiment(trained.out / "data")
    for car, sp in trained.metrics["calibration_bounds"]["training_speeds"].items():
        v = np.concatenate([t.speed for t in data.vehicles[car].train_trajectories()])
        law = trained.metrics["calibrated"][car]
        assert sp["mean"] == pytest.approx(v.mean(), rel=1e-5) and sp["std"] == pytest.approx(v.std(), rel=1e-5)
        assert sp["p05"] == pytest.approx(np.percentile(v, 5), rel=1e-5) and sp["p05"] < sp["mean"] < sp["p95"]
        assert sp["desired_gap"] == pytest.approx(law["tau"] * v.mean() + law["delta"], rel=1e-4)


def test_the_report_flags_the_bounds_and_rounds_every_law_table(trained):
    report = (trained.out / "report.md").read_text()
    record = trained.metrics["calibration_bounds"]
    assert "## Law fits on a bound" in report
    section = report.split("## Law fits on a bound")[1].split("\n## ")[0]
    calibrated = report.split("## Calibrated Eq. 1-2 per car")[1].split("\n## ")[0]
    for car, sides in record["at_bounds"]["calibrated"].items():
        law = trained.metrics["calibrated"][car]
        # two rows a car: the parameters each fit left on a bound, then what its training data fix
        on_bound, fixed = [line for line in section.splitlines() if line.startswith(f"| {car} |")]
        assert ("τ* = 0.1 (lower)" in on_bound.split("|")[2]) == ("tau" in sides), on_bound
        sp = record["training_speeds"][car]
        assert f"| {sp['p05']:.1f}-{sp['p95']:.1f} | {sp['mean']:.1f} | {sp['std']:.2f} |" in fixed
        assert f"| {sp['desired_gap']:.1f} |" in fixed
        assert ("**not identified**" in fixed) == ("tau" in sides or "delta" in sides), fixed
        if "tau" in sides:  # the parameter tables print the bound, rounded, with its mark
            assert f"| {law_value('tau', law['tau'])}{MARK} |" in calibrated
    hit = sum(1 for sides in record["at_bounds"]["calibrated"].values() if sides)
    assert f"- `calibrated`: {hit} of 2 fits with a parameter on a bound" in section
    # no parameter table prints a bound's float noise (δ* = 1.7e-52 m) in exponent form
    assert not re.search(r"\d\.?\d*e-\d", calibrated), calibrated
    # the results page says it once per recorded experiment
    page = trained.root / "page.md"
    assert federated_cli_env(["docs", "--out", str(page), "--readme", str(trained.root / "none.md")], trained.env) == 0
    assert "Law fits with a parameter on a bound of their box" in page.read_text()


def federated_cli_env(args: list[str], env: dict) -> int:
    mp = pytest.MonkeyPatch()
    for k, v in env.items():
        mp.setenv(k, v)
    try:
        return federated_cli(args)
    finally:
        mp.undo()


def test_one_rounding_for_every_law_parameter():
    assert law_value("delta", 1.74e-52) == "0.00" and law_value("delta", -1e-9) == "0.00"
    assert law_value("k_s", 0.0825693) == "0.0826" and law_value("tau", 0.1, {"tau": "lower"}) == f"0.10{MARK}"
    assert law_value("actuator_lag", 2.0) == "2.00" and law_value("k_v", 0.655431) == "0.655"
    prior = {"actuator_lag": 0.48374, "delta": 1.74e-52, "k_a": 0.0, "k_s": 0.0791539, "k_v": 0.480985, "tau": 0.1}
    assert prior_text(prior) == "k_s = 0.0792, k_v = 0.481, τ* = 0.10, δ* = 0.00, τ_a = 0.48"


# --- runs that never happened -----------------------------------------------------------------------

def law(name: str, tau: float, delta: float) -> VehicleClass:
    return VehicleClass(name=name, K=(0.1, 0.5, 0.0), tau=tau, delta=delta, a_min=-6.0, a_max=4.0, actuator_lag=0.3)


def cruise_model(features) -> GPDriverModel:
    """A GP that learned only cruising: prior mean 0, conditioned on zero accelerations."""
    model = GPDriverModel(GPSpec(features.dim, "linear", 64), features)
    model.condition(np.zeros((4, features.dim)), np.zeros(4))
    return model


def test_a_recorded_platoon_sumo_refuses_is_not_run_and_in_no_count(tmp_path):
    """A calibrated car at τ* = 0.1 s, δ* = 0 (both on their bounds) has an equilibrium gap of 1.2 m at 12 m/s,
    speed × step: SUMO does not insert its platoon, nor that of a learned model starting there."""
    features = make_feature_spec("dynamic")
    laws = {"TIGHT": law("TIGHT", 0.1, 0.0), "ROOMY": law("ROOMY", 1.5, 5.0)}
    models = {"calibrated": {c: PhysicsDriverModel(vc, DT) for c, vc in laws.items()},
              "local": {c: cruise_model(features) for c in laws}}
    st = recorded_string_stability(models, ReplaySettings(platoon_size=3, settle=2.0, tail=5.0), DT, seed=0,
                                   progress=False)
    tight, roomy = st["cars"]["TIGHT"]["empirical"], st["cars"]["ROOMY"]["empirical"]
    assert "SUMO did not insert" in tight["not_run"] and "string_stable" not in tight
    assert isinstance(roomy["string_stable"], bool)
    learned = st["learned"]["local"]
    assert "not_run" in learned["TIGHT"] and learned["TIGHT"]["matches_calibrated"] is None
    assert learned["TIGHT"]["calibrated_string_stable"] is None
    assert learned["ROOMY"]["matches_calibrated"] == (learned["ROOMY"]["string_stable"] == roomy["string_stable"])

    exp = tmp_path / "cars"
    exp.mkdir()
    cal = {c: {**vc.as_dict(), "residual_std": 0.1, "peak_gain": 1.5, "string_stable": False} for c, vc in laws.items()}
    (exp / "metrics.json").write_text(json.dumps({"experiment": "cars", "recorded": {}, "calibrated": cal}))
    (exp / "replay.json").write_text(json.dumps({"kind": "recorded", "string_stability": st}))
    results = ExperimentResults(exp)
    text = section_recorded_stability(results)
    ran = 1
    unstable = int(not roomy["string_stable"])
    assert f"**{unstable} of {ran}** in the platoon (1 platoon not run" in text
    assert "| local | TIGHT | not run: SUMO did not insert" in text
    tight_row = next(line for line in text.splitlines() if line.startswith("| local | TIGHT |"))
    assert "yes" not in tight_row and "**no**" not in tight_row.split("|")[4]
    assert "not run: SUMO did not insert" in recorded_sections.section_calibrated(results)
    summary = results_page.stability_summary({"kind": "recorded", "string_stability": st})
    assert summary["reference"]["TIGHT"][1] is None and "TIGHT" in summary["not_run"]
    matching, compared, gone = summary["learned"]["local"]
    assert (compared, gone) == (1, 1) and matching == int(learned["ROOMY"]["matches_calibrated"])


SIMULATED = """\
seed = 4
step_length = 0.1
test = ["slow"]

[profiles.slow]
kind = "cruise"
speed = 2.0
duration = 10.0

[profiles.fast]
kind = "oscillation"
speed_high = 20.0
speed_low = 15.0
decel_rate = 1.0
accel_rate = 1.0
cruise_before = 2.0
hold_low = 2.0
duration = 16.0

[classes.tight]
K = [0.1, 0.5, 0.0]
tau = 0.05
delta = 0.5
a_min = -5.0
a_max = 3.0

[classes.roomy]
K = [0.1, 0.5, 0.0]
tau = 1.5
delta = 5.0
a_min = -5.0
a_max = 3.0

[vehicles.t1]
class = "tight"
train = ["slow"]

[vehicles.r1]
class = "roomy"
train = ["slow"]

[model]
preset = "dynamic"

[replay]
platoon_size = 3
settle = 1.0
tail = 5.0
stability_scenario = "fast"
"""


def test_a_simulated_platoon_sumo_refuses_is_not_run_and_agrees_with_nothing(tmp_path, capsys):
    """``python -m federated replay``: the tight class inserts behind the 2 m/s test leader (gap 0.6 m ≥ 0.2 m)
    but not its platoon behind the 20 m/s stability leader (1.5 m < 2 m); nor its vehicle's learned platoon."""
    config = tmp_path / "tight.toml"
    config.write_text(SIMULATED)
    exp, setup = load_config(config), load_setup(config)
    features = make_feature_spec("dynamic")
    exp_dir = tmp_path / "results" / "tight"
    for v in exp.vehicles:
        save_model(cruise_model(features), exp_dir / "models" / "cruiser" / f"{v}.pt",
                   {"experiment": "tight", "vehicle": v, "method": "cruiser", "preset": "dynamic",
                    "sim_hash": exp.sim_hash, "model_hash": setup.model_hash})
    env = {"DRIVEFED_RESULTS": str(tmp_path / "results")}
    assert federated_cli_env(["replay", str(config)], env) == 0
    st = json.loads((exp_dir / "replay.json").read_text())["string_stability"]
    assert "SUMO did not insert" in st["classes"]["tight"]["empirical"]["not_run"]
    t1 = st["learned"]["cruiser"]["t1"]
    assert "not_run" in t1 and t1["matches_true"] is None and t1["true_string_stable"] is None
    assert isinstance(st["learned"]["cruiser"]["r1"]["matches_true"], bool)

    text = section_stability(ExperimentResults(exp_dir))
    row = next(line for line in text.splitlines() if line.startswith("| cruiser | t1 |"))
    assert "not run: SUMO did not insert" in row and row.endswith("| — | — | — | — |"), row  # no verdict, no match
    cls = next(line for line in text.splitlines() if line.startswith("| tight |"))
    assert "not run: SUMO did not insert" in cls and cls.endswith("| — | — |"), cls
    # the results page: no verdict for the tight class, and its learned platoon in no agreement
    metrics = {"experiment": "tight", "rmse": {"cruiser": {"t1": {"slow": 0.1}, "r1": {"slow": 0.2}}},
               "settings": {"vehicles": {"t1": {}, "r1": {}}, "features": {"preset": "dynamic"}}}
    (exp_dir / "metrics.json").write_text(json.dumps(metrics))
    page = tmp_path / "page.md"
    capsys.readouterr()
    assert federated_cli_env(["docs", "--out", str(page), "--readme", str(tmp_path / "none.md")], env) == 0
    text = page.read_text()
    analytic = "stable" if st["classes"]["tight"]["analytic"]["string_stable"] else "unstable"
    assert f"| `tight` | {analytic} | not run: SUMO did not insert" in text
    matches = int(st["learned"]["cruiser"]["r1"]["matches_true"])
    assert f"| `cruiser` | {matches} / 1 (1 not run) |" in text


# --- ties ---------------------------------------------------------------------------------------------

def simulated_results(root: Path, name: str, rmse: dict[str, float]) -> None:
    """An experiment folder whose every method has the one given (vehicle, scenario) score."""
    metrics = {"experiment": name, "rmse": {m: {"v1": {"wave": x}} for m, x in rmse.items()},
               "settings": {"vehicles": {"v1": {}}, "features": {"preset": "dynamic"}}}
    (root / name).mkdir(parents=True, exist_ok=True)
    (root / name / "metrics.json").write_text(json.dumps(metrics))


def docs_pages(root: Path, tmp: Path) -> tuple[str, str]:
    readme = tmp / "README.md"
    readme.write_text(f"{results_page.BEGIN}\n{results_page.END}\n")
    page = tmp / "results.md"
    assert federated_cli_env(["docs", "--out", str(page), "--readme", str(readme)], {"DRIVEFED_RESULTS": str(root)}) == 0
    return readme.read_text(), page.read_text()


def test_differences_below_the_resolution_are_ties_on_the_readme_and_the_results_page(tmp_path):
    root = tmp_path / "results"
    simulated_results(root, "noise_free", {"local": 0.000103, "pooled": 0.0162, "personalized_mean": 0.000105})
    simulated_results(root, "percent", {"local": 1.22, "pooled": 0.880, "pooled_mean": 0.884, "federated": 0.9})
    simulated_results(root, "clear", {"local": 0.5, "personalized": 0.4})
    readme, page = docs_pages(root, tmp_path)
    assert "| `noise_free` | simulated | 1 | 0.000103 | 0.0162 | — | — | 0.000105 | tie: `local`, `personalized_mean` |" in readme
    assert "| tie: `pooled`, `pooled_mean` |" in readme.split("`percent`")[1].splitlines()[0]
    assert "| `personalized` 0.4 |" in readme.split("`clear`")[1].splitlines()[0]
    assert readme.count(RULE) == 1 and page.count(RULE) == 1
    # the other one within floating-point rounding now lowest: the same pages, byte for byte
    simulated_results(root, "noise_free", {"local": 0.000105, "pooled": 0.0162, "personalized_mean": 0.000103 * (1 - 1e-12)})
    again = docs_pages(root, tmp_path)
    assert again[0].replace("0.000105 | 0.0162 | — | — | 0.000103", "0.000103 | 0.0162 | — | — | 0.000105") == readme


def test_the_rule_resolution_is_one_percent_or_a_millimetre_per_second():
    assert tied(0.000103, 0.000105) and tied(1e-6, 9e-4) and not tied(1e-6, 1.1e-3)
    assert tied(0.880, 0.888) and not tied(0.880, 0.890)
    assert best({"a": 0.4, "b": 0.5}) == ["a"] and best({"b": 0.3533, "a": 0.352, "c": 0.36}) == ["b", "a"]


def test_recorded_checks_count_a_tie_as_at_most_and_not_as_a_win():
    """The checks against the calibrated law: 0.5 % higher is still "≤" (a tie), 0.3 % lower is no win."""
    def entry(speed):
        return {"speed_rmse_windows": speed, "gap_rmse_windows": 2.0, "crashes_windows": 0, "windows": 2,
                "speed_rmse_whole": speed, "gap_rmse_whole": 3.0, "crashes_whole": 0}
    cars = [f"CAR_{i}" for i in range(10)]
    metrics = {"experiment": "exp_onefile",
               "recorded": {"calibrated": {c: {"f": entry(0.5)} for c in cars},
                            "personalized": {c: {"f": entry(0.5025)} for c in cars},
                            "local": {c: {"f": entry(0.504)} for c in cars}}}
    checks = {what: (ok, numbers) for what, ok, numbers in recorded_sections.targets(metrics)}
    assert checks["`personalized` ≤ `calibrated` speed RMSE, median car"][0]
    assert checks["`personalized` ≤ `calibrated` speed RMSE for ≥ 6 of 10 cars"] == (True, "10 of 10")
    assert checks["one file: `personalized` beats `local` for ≥ 7 of 10 cars"] == (False, "0 of 10")


# --- make docs and the tracked pages --------------------------------------------------------------------

def test_docs_keeps_the_tracked_pages_until_every_shipped_experiment_has_results(tmp_path):
    """``python -m federated docs`` in a checkout whose scenarios/ has two experiments and a traffic one."""
    checkout = tmp_path / "checkout"
    (checkout / "scenarios" / "networks").mkdir(parents=True)
    (checkout / "docs").mkdir()
    for name in ("exp_a", "exp_b"):
        (checkout / "scenarios" / f"{name}.toml").write_text("# an experiment\n")
    (checkout / "scenarios" / "networks" / "exp9_ring.toml").write_text("# a traffic experiment\n")
    (checkout / "scenarios" / "networks" / "ring_learned.toml").write_text("# not run by make reproduce\n")
    readme_text = f"# x\n{results_page.BEGIN}\n| `exp_a` | row |\n| `exp_b` | row |\n{results_page.END}\n"
    (checkout / "README.md").write_text(readme_text)
    (checkout / "docs" / "results.md").write_text("# Results\n\n## exp_a\n\n## exp_b\n")
    root = tmp_path / "results"
    simulated_results(root, "exp_a", {"local": 0.5, "personalized": 0.4})
    env = {"DRIVEFED_RESULTS": str(root)}

    proc = run(["federated", "docs"], env, cwd=checkout)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.startswith("note: ") and proc.stderr.count("\n") == 1, proc.stderr
    assert "1 of the 3 experiments of scenarios/ (missing: exp9_ring, exp_b)" in proc.stderr
    assert f"wrote {root / 'results.md'}" in proc.stderr and "docs/results.md and README.md are left" in proc.stderr
    assert (checkout / "README.md").read_text() == readme_text
    assert (checkout / "docs" / "results.md").read_text() == "# Results\n\n## exp_a\n\n## exp_b\n"
    partial = (root / "results.md").read_text()
    assert "## exp_a" in partial and "## exp_b" not in partial

    (checkout / "scenarios" / "networks" / "exp9_ring.toml").unlink()
    simulated_results(root, "exp_b", {"local": 0.3, "personalized": 0.2})
    proc = run(["federated", "docs"], env, cwd=checkout)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    page = (checkout / "docs" / "results.md").read_text()
    assert "## exp_a" in page and "## exp_b" in page and "| `exp_b` | simulated |" in (checkout / "README.md").read_text()


# --- the front door's numbers ---------------------------------------------------------------------------

def test_the_readme_and_getting_started_state_the_same_times_and_counts():
    readme = (REPO / "README.md").read_text()
    start = (REPO / "docs" / "getting-started.md").read_text()
    for pattern in (r"`make reproduce` takes about (\d+) minutes", r"`make test` runs ~(\d+) tests",
                    r"~\d+ tests[^.]*?in about (\d+) minutes"):
        got = [re.findall(pattern, " ".join(text.split())) for text in (readme, start)]
        assert got[0] and got[0] == got[1], (pattern, got)
    for text in (readme, start):
        assert "state_dict" not in text
    assert "a drivefed model file" in start and "federated.load_model" in start
