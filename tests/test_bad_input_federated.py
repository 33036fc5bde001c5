"""Bad input to ``python -m federated train`` / ``replay``: one ``error:`` line naming file and
key/row/path, the documented exit code, no traceback, and the earlier results byte-identical.

The earlier results are one real smoke run (generate, train, replay), made once for the
module. Pure validation and tampered files call ``federated.__main__.main`` in-process;
disks (read-only folder, file-size limit, a file as results folder) and signals run
``python -m federated`` in a subprocess. A config is always written as ``<case>/smoke.toml``:
a run that passed would replace the earlier smoke results.
"""
from __future__ import annotations

import fcntl
import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from badinput import READ_ONLY_REASON, REPO, check_failure, run_cli, run_inprocess, snapshot
from federated.__main__ import main as federated_main
from federated.config import load_setup
from federated.pipelines.train import write_outputs
from federated.records import record_text

SMOKE = REPO / "scenarios" / "smoke" / "smoke.toml"
TEXT = SMOKE.read_text()
# Trains in a few seconds: the runs that must get as far as writing.
FAST = '\n[model]\nmethods = ["local"]\n[federated]\nrounds = 1\nlocal_steps = 2\n'
A1 = "a1.pt"


def sub(*pairs: str):
    """A config transform replacing old → new (each old must occur) in the smoke config."""
    def edit(text: str) -> str:
        for old, new in zip(pairs[::2], pairs[1::2]):
            assert old in text, old
            text = text.replace(old, new, 1)
        return text
    return edit


def add(table: str):
    """The smoke config with ``table`` (TOML text) appended."""
    return lambda text: text + "\n" + table + "\n"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A tmp folder with a SUMO cache and the earlier results of one smoke generate + train + replay."""
    root = tmp_path_factory.mktemp("badinput_fed")
    env = {"DRIVEFED_RESULTS": str(root / "results"), "DRIVEFED_CACHE": str(root / "cache")}
    for args in (["-m", "sim", "generate", SMOKE], ["-m", "federated", "train", SMOKE],
                 ["-m", "federated", "replay", SMOKE]):
        done = run_cli(args, env=env, timeout=600)
        assert done.code == 0, done.stderr[-3000:]
    return root, env


@pytest.fixture
def earlier(workspace, monkeypatch):
    """(workspace root, env, results folder, snapshot) with the env set in this process too."""
    root, env = workspace
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    results = Path(env["DRIVEFED_RESULTS"])
    return root, env, results, snapshot(results)


def case_dir(root: Path, name: str) -> Path:
    folder = root / "cases" / name
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    return folder


def write_case(root: Path, name: str, transform) -> Path:
    config = case_dir(root, name) / "smoke.toml"
    config.write_text(transform(TEXT))
    return config


def copy_results(root: Path, results: Path, name: str) -> Path:
    """A private copy of the earlier results (symlinks kept), for cases that tamper with them."""
    copy = case_dir(root, name) / "results"
    shutil.copytree(results, copy, symlinks=True)
    return copy


# (id, command, config transform, names the error line must contain besides the config path)
CONFIG_CASES = [
    ("model_not_table", "train", lambda t: "model = 3\n" + t, ["model", "table"]),
    ("report_unknown_key", "train", add("[report]\ncolour = 1"), ["report.colour", "unknown key"]),
    ("report_claims_unknown", "train", add('[report]\npaper_claims = "exp9"'), ["report.paper_claims", "'exp9'"]),
    ("model_preset_unknown", "train", add('[model]\npreset = "warp"'), ["model.preset", "'warp'"]),
    ("model_unknown_key", "train", add("[model]\ncolour = 1"), ["model.colour", "unknown key"]),
    ("model_methods_empty", "train", add("[model]\nmethods = []"), ["model.methods", "non-empty"]),
    ("model_method_unknown", "train", add('[model]\nmethods = ["magic"]'), ["model.methods", "'magic'"]),
    ("model_personalized_alone", "train", add('[model]\nmethods = ["personalized"]'), ["model.methods", "federated"]),
    ("model_cond_cap_zero", "train", add("[model]\ncond_cap = 0"), ["model.cond_cap", ">= 1"]),
    ("model_inputs_paper", "train", add('[model]\ninputs = ["gap"]'), ["model.inputs", "dynamic"]),
    ("federated_rounds_zero", "train", add("[federated]\nrounds = 0"), ["federated.rounds", ">= 1"]),
    ("federated_lr_negative", "train", add("[federated]\nlr = -0.1"), ["federated.lr", "> 0"]),
    ("federated_lr_nan", "train", add("[federated]\nlr = nan"), ["federated.lr", "finite"]),
    ("federated_optimizer", "train", add('[federated]\noptimizer = "lbfgs"'), ["federated.optimizer", "'lbfgs'"]),
    ("federated_unknown_key", "train", add("[federated]\ncolour = 1"), ["federated.colour", "unknown key"]),
    ("federated_batch_one", "train", add("[federated]\nbatch_size = 1"), ["federated.batch_size", ">= 2"]),
    ("federated_runner", "train", add('[federated]\nrunner = "mpi"'), ["federated.runner", "'mpi'"]),
    ("federated_min_replies_above_vehicles", "train", add("[federated]\nmin_replies = 3"),
     ["federated.min_replies", "2 vehicle(s)"]),
    ("federated_min_vehicles_above_vehicles", "train", add("[federated]\nmin_vehicles = 3"),
     ["federated.min_vehicles", "3 is more than", "2 vehicle(s)"]),
    ("federated_min_vehicles_zero", "train", add("[federated]\nmin_vehicles = 0"), ["federated.min_vehicles", ">= 1"]),
    ("federated_min_vehicles_text", "train", add('[federated]\nmin_vehicles = "all"'),
     ["federated.min_vehicles", "integer", "'all'"]),
    ("federated_min_vehicles_below_min_replies", "train", add("[federated]\nmin_replies = 2\nmin_vehicles = 1"),
     ["federated.min_vehicles", "below federated.min_replies = 2", "never aggregate"]),
    ("replay_unknown_key", "replay", add("[replay]\ncolour = 1"), ["replay.colour", "unknown key"]),
    ("replay_settle_exhausts_memory", "replay", add("[replay]\nsettle = 1e9"), ["replay.settle", "1000000"]),
    ("replay_tail_exhausts_memory", "replay", add("[replay]\ntail = 1e9"), ["replay.tail", "1000000"]),
    ("replay_platoon_exhausts_memory", "replay", add("[replay]\nplatoon_size = 100000"),
     ["replay.platoon_size", "1000000"]),
    ("replay_platoon_zero", "replay", add("[replay]\nplatoon_size = 0"), ["replay.platoon_size", ">= 1"]),
    ("replay_settle_negative", "replay", add("[replay]\nsettle = -1.0"), ["replay.settle", ">= 0"]),
    ("replay_stability_unknown", "replay", add('[replay]\nstability_scenario = "storm"'),
     ["replay.stability_scenario", "'storm'"]),
    ("replay_method_unknown", "replay", add('[replay]\nmethods = ["magic"]'),
     ["replay.methods", "unknown method 'magic'", "trained: local, local_mean"]),
    ("replay_methods_empty", "replay", add("[replay]\nmethods = []"), ["replay.methods", "non-empty"]),
    # stale inputs: the config changed after `generate` (train) or after `train` (replay)
    ("stale_vehicle_added", "train", add('[vehicles.a2]\nclass = "acc"\ntrain = ["cruise"]'),
     ["manifest.json", "stale datasets", "vehicles.a2 added", "make scenarios CONFIG="]),
    ("stale_K_changed", "train", sub("K = [0.3, 0.6, -0.01]", "K = [0.4, 0.6, -0.01]"),
     ["manifest.json", "classes.acc changed", "make scenarios CONFIG="]),
    ("stale_seed_changed", "train", sub("seed = 3", "seed = 4"), ["manifest.json", "seed changed", "make scenarios"]),
    ("stale_profile_changed", "train", sub("speed = 10.0", "speed = 11.0"),
     ["manifest.json", "profiles.cruise changed", "make scenarios"]),
    ("stale_vehicle_retrained_on", "train", sub('train = ["brake"]', 'train = ["cruise"]'),
     ["manifest.json", "vehicles.p1 changed", "make scenarios"]),
    ("replay_after_federated_changed", "replay", add("[federated]\nlr = 0.1"),
     ["models/local/a1.pt", "[model]/[federated]", "federated.lr changed", "make train CONFIG="]),
    ("replay_after_model_changed", "replay", add("[model]\ncond_cap = 100"),
     ["models/local/a1.pt", "model.cond_cap changed", "make train CONFIG="]),
    ("replay_after_sim_changed", "replay", sub("K = [10.0, 0.01, -0.01]", "K = [9.0, 0.01, -0.01]"),
     ["models/local/a1.pt", "simulation part", "make scenarios CONFIG=", "make train CONFIG="]),
]


@pytest.mark.parametrize("name, command, transform, names", CONFIG_CASES, ids=[c[0] for c in CONFIG_CASES])
def test_bad_config(earlier, name, command, transform, names):
    root, _, results, before = earlier
    config = write_case(root, name, transform)
    outcome = run_inprocess(federated_main, [command, str(config)])
    check_failure(outcome, 2, [config, *names], before=before, results=results)


def test_a_bad_config_is_answered_before_the_pipeline_is_imported(tmp_path):
    """``train`` reads its first config before importing torch and the pipeline: the same line, at once."""
    config = write_case(tmp_path, "unknown_method", add('[model]\nmethods = ["nope"]'))
    code = ("import sys\nfrom federated.__main__ import main\n"
            f"rc = main(['train', {str(config)!r}])\n"
            "print(rc, 'torch' in sys.modules, 'federated.pipelines.train' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.stdout.split() == ["2", "False", "False"], done.stderr[-2000:]
    assert done.stderr.count("error:") == 1 and str(config) in done.stderr and "nope" in done.stderr


# A [recorded] experiment (two OpenACC excerpts, one cheap method): trains in ~10 s.
OPENACC = REPO / "tests" / "data" / "openacc"
RECORDED = f"""\
seed = 3
step_length = 0.1

[recorded]
format = "openacc"
train = ["{OPENACC / 'mixed_dynamic_part7_excerpt.csv.gz'}"]
test = ["{OPENACC / 'short_setting_dynamic_part26_excerpt.csv.gz'}"]
vehicles = ["TESLA_MODELS", "TOYOTA_RAV4"]

[model]
preset = "dynamic"
inputs = ["gap", "dv", "speed", "leader_accel", "accel"]
methods = ["local"]
cond_cap = 32
calibration_starts = 1
residual_scales = [0.0]

[federated]
rounds = 1
local_steps = 2
"""


@pytest.fixture(scope="module")
def recorded_workspace(tmp_path_factory):
    """(root, env, results) after one generate + train of the small [recorded] experiment ``rec``."""
    root = tmp_path_factory.mktemp("badinput_recorded")
    config = root / "rec.toml"
    config.write_text(RECORDED)
    env = {"DRIVEFED_RESULTS": str(root / "results"), "DRIVEFED_CACHE": str(root / "cache")}
    for args in (["-m", "sim", "generate", config], ["-m", "federated", "train", config]):
        done = run_cli(args, env=env, timeout=600)
        assert done.code == 0, done.stderr[-3000:]
    return root, env, root / "results"


# the config changed after `train`: every model file records the sim_hash and model_hash it was trained under
STALE_RECORDED_CASES = [
    ("recorded_model_changed", sub("cond_cap = 32", "cond_cap = 33"),
     ["[model]/[federated]", "model.cond_cap changed", "make train CONFIG="]),
    ("recorded_prior_changed", sub("residual_scales = [0.0]", "residual_scales = [0.0, 0.5]"),
     ["[model]/[federated]", "model.residual_scales changed", "make train CONFIG="]),
    ("recorded_federated_changed", add("lr = 0.1"), ["federated.lr changed", "make train CONFIG="]),
    ("recorded_sim_changed", sub("seed = 3", "seed = 4"),
     ["simulation part", "make scenarios CONFIG=", "make train CONFIG="]),
]


@pytest.mark.parametrize("name, transform, names", STALE_RECORDED_CASES, ids=[c[0] for c in STALE_RECORDED_CASES])
def test_replay_of_recorded_refuses_stale_models(recorded_workspace, monkeypatch, name, transform, names):
    """A [recorded] experiment's models (calibrated, kind linear_acc, first) are refused as stale."""
    root, env, results = recorded_workspace
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    config = case_dir(root, name) / "rec.toml"
    config.write_text(transform(RECORDED))
    before = snapshot(results)
    outcome = run_inprocess(federated_main, ["replay", str(config)])
    model = results / "rec" / "models" / "calibrated" / "TESLA_MODELS.pt"
    check_failure(outcome, 2, [model, config, *names], before=before, results=results)


def _payload(path: Path) -> dict:
    return torch.load(path, weights_only=True)


def edit_model(edit):
    """Tamper with models/local/a1.pt: ``edit(payload)`` changes it in place."""
    def mutate(exp: Path) -> Path:
        path = exp / "models" / "local" / A1
        payload = _payload(path)
        edit(payload)
        path.unlink()
        torch.save(payload, path)
        return path
    return mutate


def model_bytes(make):
    """Replace models/local/a1.pt by ``make(old bytes)`` (None: delete it; "<folder>": a folder)."""
    def mutate(exp: Path) -> Path:
        path = exp / "models" / "local" / A1
        old = path.read_bytes()
        path.unlink()
        new = make(old)
        if new == "<folder>":
            path.mkdir()
        elif new is not None:
            path.write_bytes(new)
        return path
    return mutate


def other_file(method: str, vehicle: str):
    """Copy models/<method>/<vehicle>.pt over models/local/a1.pt."""
    def mutate(exp: Path) -> Path:
        path = exp / "models" / "local" / A1
        path.unlink()
        shutil.copyfile(exp / "models" / method / f"{vehicle}.pt", path)
        return path
    return mutate


def setitem(mapping, key, value):
    mapping[key] = value


def set_param(name: str, value: float):
    def edit(payload):
        payload["state_dict"][name] = torch.full_like(payload["state_dict"][name], value)
    return edit


# (id, mutate(experiment folder) -> the file, names besides the file)
MODEL_CASES = [
    ("model_nan_parameter", edit_model(set_param("log_lengthscale", float("nan"))), ["log_lengthscale", "non-finite"]),
    ("model_inf_parameter", edit_model(set_param("log_sigma_o", float("inf"))), ["log_sigma_o", "non-finite"]),
    ("model_parameter_out_of_box", edit_model(set_param("log_sigma_eps", 1e6)), ["log_sigma_eps", "out of range"]),
    ("model_parameter_wrong_shape", edit_model(lambda p: setitem(p["state_dict"], "log_lengthscale", torch.zeros(7,
                                                                  dtype=torch.float64))), ["log_lengthscale", "shape"]),
    ("model_conditioning_nan", edit_model(lambda p: p["state_dict"]["cond_t"].fill_(float("nan"))),
     ["cond_z/cond_t", "non-finite"]),
    ("model_format_v1", edit_model(lambda p: setitem(p, "format", "drivefed-model/1")), ["'drivefed-model/1'", "make train"]),
    ("model_kind_unknown", edit_model(lambda p: setitem(p, "kind", "svm")), ["'svm'"]),
    ("model_no_about", edit_model(lambda p: p.pop("about")), ["about", "missing"]),
    ("model_of_other_experiment", edit_model(lambda p: setitem(p["about"], "experiment", "exp1")),
     ["about.experiment", "'exp1'", "'smoke'"]),
    ("model_of_other_vehicle", other_file("local", "p1"), ["about.vehicle", "'p1'", "'a1'"]),
    ("model_of_other_method", other_file("personalized", "a1"), ["about.method", "'personalized'", "'local'"]),
    ("model_truncated", model_bytes(lambda b: b[:101]), ["damaged", "truncated"]),
    ("model_garbage", model_bytes(lambda b: b"hello"), ["not a drivefed model file", "zip"]),
    ("model_empty", model_bytes(lambda b: b""), ["not a drivefed model file"]),
    ("model_missing", model_bytes(lambda b: None), ["model file missing", "make train"]),
    ("model_a_folder", model_bytes(lambda b: "<folder>"), ["model file missing"]),
]


@pytest.mark.parametrize("name, mutate, names", MODEL_CASES, ids=[c[0] for c in MODEL_CASES])
def test_bad_model_file(earlier, monkeypatch, name, mutate, names):
    """A tampered model file: replay refuses it naming the file; the (tampered) results stay as they were."""
    root, _, results, _ = earlier
    copy = copy_results(root, results, name)
    path = mutate(copy / "smoke")
    monkeypatch.setenv("DRIVEFED_RESULTS", str(copy))
    before = snapshot(copy)
    outcome = run_inprocess(federated_main, ["replay", str(SMOKE)])
    check_failure(outcome, 2, [path, *names], before=before, results=copy)


def _drop_sim_hash(data: Path) -> None:
    manifest = json.loads((data / "manifest.json").read_text())
    del manifest["sim_hash"]
    (data / "manifest.json").write_text(json.dumps(manifest))


def _nan_row(data: Path) -> None:
    path = data / "a1__cruise.csv"
    lines = path.read_text().splitlines()
    cells = lines[5].split(",")
    cells[3] = "nan"
    lines[5] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("name, mutate, names", [
    ("manifest_without_sim_hash", _drop_sim_hash, ["manifest.json", "no sim_hash", "make scenarios"]),
    ("dataset_nan_row", _nan_row, ["a1__cruise.csv", "line 6", "'speed'"]),
    ("dataset_missing", lambda d: (d / "p1__wave.csv").unlink(), ["p1__wave.csv", "missing"]),
], ids=["manifest_without_sim_hash", "dataset_nan_row", "dataset_missing"])
def test_bad_dataset_for_train(earlier, monkeypatch, name, mutate, names):
    root, _, results, _ = earlier
    copy = copy_results(root, results, name)
    mutate(copy / "smoke" / "data")
    monkeypatch.setenv("DRIVEFED_RESULTS", str(copy))
    before = snapshot(copy)
    check_failure(run_inprocess(federated_main, ["train", str(SMOKE)]), 2, names, before=before, results=copy)


def test_nothing_to_replay(earlier, capsys):
    """``test = []``: replay says there is nothing to replay and exits 0; results untouched."""
    root, _, results, before = earlier
    config = write_case(root, "test_empty", sub('test = ["wave"]', "test = []"))
    outcome = run_inprocess(federated_main, ["replay", str(config)])
    assert outcome.code == 0 and not outcome.stderr.strip(), outcome.stderr
    assert "nothing to replay" in outcome.stdout and str(config) in outcome.stdout
    assert snapshot(results) == before


NO_TEST = {
    # the smoke config without test scenarios, every stage that scores: sharing, personalization, a privacy sweep
    "simulated": (lambda: sub('test = ["wave"]', "test = []")(TEXT) + '\n[model]\nmethods = ["local", "federated", '
                  '"personalized"]\n[federated]\nrounds = 1\nlocal_steps = 2\npersonalization_steps = 2\n'
                  "privacy_sweep = {noise_multipliers = [1.0], repeats = 1}\n", ["local", "federated", "personalized"],
                  ["a1", "p1"]),
    # the [recorded] experiment without test files
    "recorded": (lambda: sub('test = ["', '# test = ["', 'methods = ["local"]', 'methods = ["local", "federated"]')(
        RECORDED) + 'privacy_sweep = {noise_multipliers = [1.0], repeats = 1, methods = ["federated"]}\n',
                 ["calibrated", "local", "federated"], ["TESLA_MODELS", "TOYOTA_RAV4"]),
}


@pytest.mark.parametrize("kind", list(NO_TEST))
def test_nothing_to_score(tmp_path, kind):
    """``test = []``: `train` trains every model, scores nothing, says so in one stdout line and in report.md; exit 0."""
    text, methods, vehicles = NO_TEST[kind]
    config = tmp_path / "notest.toml"
    config.write_text(text())
    env = {"DRIVEFED_RESULTS": str(tmp_path / "results"), "DRIVEFED_CACHE": str(tmp_path / "cache")}
    assert run_cli(["-m", "sim", "generate", config], env=env).code == 0
    done = run_cli(["-m", "federated", "train", config], env=env)
    assert done.code == 0 and "Traceback" not in done.stderr and "error:" not in done.stderr, done.stderr[-3000:]
    exp = tmp_path / "results" / "notest"
    assert done.stdout.splitlines() == [f"notest: no test scenarios: models trained, nothing scored "
                                        f"(wrote {exp}/metrics.json, report.md, figures/, models/)"]
    assert sorted(p.name for p in (exp / "models").iterdir()) == sorted(methods)
    for method in methods:
        assert sorted(p.name for p in (exp / "models" / method).iterdir()) == [f"{v}.pt" for v in vehicles]
    metrics = json.loads((exp / "metrics.json").read_text())
    assert metrics["rmse"] == {} and metrics["uncertainty"] == {}
    assert metrics["privacy"]["sweep"] == {"skipped": "no test scenarios: nothing to score, no private model trained"}
    report = (exp / "report.md").read_text()
    assert "No test scenarios (`test = []`): the models were trained, nothing was scored." in report
    assert "Privacy sweep: skipped (no test scenarios" in report
    assert "## Predictive uncertainty" not in report and "## Checks against the paper's claims" not in report
    assert not (exp / "figures" / "uncertainty").exists()


# --- real processes: disks and signals --------------------------------------------------

def fast_config(root: Path, name: str) -> Path:
    return write_case(root, name, add(FAST))


def test_train_read_only_results(earlier):
    """The experiment's folder read-only: exit 1 naming the path and the reason, before any training."""
    root, env, results, before = earlier
    config = fast_config(root, "train_read_only")
    exp = results / "smoke"
    outcome = run_cli(["-m", "federated", "train", config], env=env, read_only=[exp, exp / ".outputs"])
    check_failure(outcome, 1, [exp / ".outputs", READ_ONLY_REASON, "left as they were"], before=before, results=results)


def test_replay_read_only_results(earlier):
    root, env, results, before = earlier
    exp = results / "smoke"
    outcome = run_cli(["-m", "federated", "replay", SMOKE], env=env, read_only=[exp, exp / ".outputs"])
    check_failure(outcome, 1, [exp / ".outputs", READ_ONLY_REASON], before=before, results=results)


def test_results_variable_is_a_file(earlier):
    root, env, results, before = earlier
    regular = case_dir(root, "results_file") / "results"
    regular.write_text("not a folder\n")
    for command in ("train", "replay"):
        outcome = run_cli(["-m", "federated", command, SMOKE], env={**env, "DRIVEFED_RESULTS": str(regular)})
        check_failure(outcome, 1, [regular / "smoke", "Not a directory"], before=before, results=results)
    assert regular.read_text() == "not a folder\n"


def test_train_file_size_limit(earlier):
    """A full disk (ulimit -f) after the model files are written: exit 1, and models/ is the old one too."""
    root, env, results, before = earlier
    config = fast_config(root, "train_fsize")
    outcome = run_cli(["-m", "federated", "train", config], env=env, file_size=20000)
    check_failure(outcome, 1, [results / "smoke", "File too large"], before=before, results=results)


def test_replay_file_size_limit(earlier):
    root, env, results, before = earlier
    outcome = run_cli(["-m", "federated", "replay", SMOKE], env=env, file_size=20000)
    check_failure(outcome, 1, [results / "smoke", "File too large"], before=before, results=results)


def hold_lock(exp: Path):
    """Hold ``.outputs/lock`` as a concurrent writer would: a run then waits with its outputs staged."""
    fh = open(exp / ".outputs" / "lock", "a")
    fcntl.flock(fh, fcntl.LOCK_EX)
    return fh


def staging_folders(exp: Path) -> list[str]:
    return sorted(p.name for p in (exp / ".outputs").iterdir() if p.name.startswith(".staging-"))


@pytest.mark.parametrize("sig, code, word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")],
                         ids=["sigint", "sigterm"])
def test_signal_while_outputs_staged(earlier, sig, code, word):
    """A signal in the writing phase (outputs staged, waiting to swap): one line, 130/143, nothing changed."""
    root, env, results, before = earlier
    config = fast_config(root, f"signal_{code}")
    lock = hold_lock(results / "smoke")
    try:
        outcome = run_cli(["-m", "federated", "train", config], env=env, signal=sig, signal_after="waiting for",
                          signal_delay=0.2)
    finally:
        lock.close()
    assert "waiting for another run" in outcome.stderr
    check_failure(outcome, code, [word], before=before, results=results)


def test_signal_during_replay_runs(earlier):
    root, env, results, before = earlier
    outcome = run_cli(["-m", "federated", "replay", SMOKE], env=env, signal=signal.SIGTERM,
                      signal_after="smoke replay", signal_delay=0.5)
    check_failure(outcome, 143, ["terminated"], before=before, results=results)


def visible(snap: dict) -> dict:
    return {k: v for k, v in snap.items() if "/.staging-" not in k}


def test_sigkill_while_staged_then_rerun_recovers(earlier):
    """SIGKILL with the outputs staged: the old outputs are what a user reads; a rerun removes the
    dead run's staging folder by itself and swaps in a complete new set."""
    root, env, _, _ = earlier
    original = Path(env["DRIVEFED_RESULTS"])
    results = copy_results(root, original, "sigkill")
    env = {**env, "DRIVEFED_RESULTS": str(results)}
    exp = results / "smoke"
    before = snapshot(results)
    config = fast_config(root, "sigkill_config")
    lock = hold_lock(exp)
    try:
        outcome = run_cli(["-m", "federated", "train", config], env=env, signal=signal.SIGKILL,
                          signal_after="waiting for", signal_delay=0.2)
    finally:
        lock.close()
    assert outcome.code == -signal.SIGKILL
    after = snapshot(results)
    assert len(staging_folders(exp)) == 1 and (exp / ".outputs" / staging_folders(exp)[0] / "metrics.json").is_file()
    assert visible(after) == before
    done = run_cli(["-m", "federated", "train", config], env=env)
    assert done.code == 0, done.stderr[-2000:]
    assert staging_folders(exp) == []
    versions = [p.name for p in (exp / ".outputs").iterdir() if p.name.startswith("v-")]
    assert versions == [(exp / ".outputs" / "current").readlink().name]
    metrics = json.loads((exp / "metrics.json").read_text())
    assert metrics["settings"]["model"]["methods"] == ["local"]
    assert sorted(p.name for p in (exp / "models").iterdir()) == ["local"]
    # the earlier replay drove the earlier models: removed with them, and the report says nothing of it
    assert not (exp / "replay.json").exists() and not (exp / "figures" / "replay").exists()
    assert "## Closed-loop replay in SUMO" not in (exp / "report.md").read_text()


def test_train_keeps_the_replay_only_while_metrics_are_identical(earlier):
    """A seeded rerun (metrics.json byte-identical: the same models) keeps replay.json and
    figures/replay/; any change to metrics.json removes them."""
    root, _, results, _ = earlier
    stage = (copy_results(root, results, "replay_kept") / "smoke" / ".outputs" / "current").resolve()
    replay = (results / "smoke" / "replay.json").read_bytes()
    replay_figures = sorted(p.name for p in (stage / "figures" / "replay").iterdir())
    assert replay_figures and b"replay" in replay
    setup = load_setup(SMOKE)
    text = (stage / "metrics.json").read_text()
    write_outputs(setup, stage, {}, {}, text)
    assert (stage / "replay.json").read_bytes() == replay
    assert sorted(p.name for p in (stage / "figures" / "replay").iterdir()) == replay_figures
    assert "## Closed-loop replay in SUMO" in (stage / "report.md").read_text()
    changed = json.loads(text)
    changed["rmse"]["local"]["a1"] = {k: v + 0.01 for k, v in changed["rmse"]["local"]["a1"].items()}
    write_outputs(setup, stage, {}, {}, record_text(changed))
    assert not (stage / "replay.json").exists() and not (stage / "figures" / "replay").exists()
    assert "## Closed-loop replay in SUMO" not in (stage / "report.md").read_text()


def test_leftovers_of_killed_runs_are_removed(earlier):
    """Whatever instant a run died at (staging folder, renamed version, temp links), the next run cleans up."""
    root, env, _, _ = earlier
    results = copy_results(root, Path(env["DRIVEFED_RESULTS"]), "leftovers")
    out = results / "smoke" / ".outputs"
    (out / ".staging-dead1").mkdir()
    (out / ".staging-dead1" / "metrics.json").write_text("{}")
    (out / "v-orphan").mkdir()
    (out / ".current-v-orphan").symlink_to("v-orphan")
    (out / ".link-models").symlink_to("current/models")
    (out / ".legacy-models").mkdir()
    done = run_cli(["-m", "federated", "replay", SMOKE], env={**env, "DRIVEFED_RESULTS": str(results)})
    assert done.code == 0, done.stderr[-2000:]
    names = sorted(p.name for p in out.iterdir())
    assert names == ["current", "lock", (out / "current").readlink().name]


def test_replay_method_not_trained(earlier, monkeypatch):
    """A known method without models: 'not trained', naming replay.methods and what to rerun."""
    root, _, results, _ = earlier
    copy = copy_results(root, results, "untrained")
    shutil.rmtree((copy / "smoke" / "models" / "local").resolve())
    config = write_case(root, "untrained_config", add('[replay]\nmethods = ["local"]'))
    monkeypatch.setenv("DRIVEFED_RESULTS", str(copy))
    before = snapshot(copy)
    check_failure(run_inprocess(federated_main, ["replay", str(config)]), 2,
                  [config, "replay.methods", "'local' was not trained", "[model].methods", "make train"],
                  before=before, results=copy)


def test_recorded_quorum_above_its_cars_is_refused_before_any_work(recorded_workspace, monkeypatch):
    """A [recorded] experiment's cars come from its datasets: min_replies above them is bad input
    found when the data are read, before any car is calibrated (exit 2, results untouched)."""
    root, env, results = recorded_workspace
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    config = case_dir(root, "recorded_min_replies") / "rec.toml"
    config.write_text(add("min_replies = 3")(RECORDED))
    before = snapshot(results)
    outcome = run_inprocess(federated_main, ["train", str(config)])
    check_failure(outcome, 2, [config, "federated.min_replies", "3 is more than the experiment's 2 vehicle(s) "
                                         "in its datasets"], before=before, results=results)
