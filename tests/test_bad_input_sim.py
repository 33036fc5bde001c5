"""Bad input to ``python -m sim generate``: one ``error:`` line naming file and key/row/path,
the documented exit code, no traceback, and the earlier smoke results byte-identical.

The earlier results are one real smoke run, generated once for the module. Pure
validation cases call ``sim.__main__.main`` in-process; exit codes of real processes,
disks (read-only folder, file-size limit, a file as results folder), SUMO failures and
signals run ``python -m sim generate`` in a subprocess.
"""
from __future__ import annotations

import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from badinput import READ_ONLY_REASON, REPO, check_failure, run_cli, run_inprocess, snapshot
from sim.__main__ import main as sim_main

SMOKE = REPO / "scenarios" / "smoke" / "smoke.toml"
TEXT = SMOKE.read_text()
CRUISE = '[profiles.cruise]\nkind = "cruise"\nspeed = 10.0\nduration = 3.0'
A1 = '[vehicles.a1]\nclass = "acc"\ntrain = ["cruise", "brake"]'
GENERATE = ["-m", "sim", "generate"]


# a sampled fleet on the smoke profiles, one minute of training data a vehicle (600 samples + the 75 of wave)
FLEET = """
[fleet]
size = {size}
[fleet.families.law]
share = 1.0
k_s = 0.3
k_v = 0.6
k_a = 0.0
tau = { uniform = [1.2, 1.6] }
delta = 5.0
a_min = -4.0
a_max = 2.5
[fleet.scenarios]
train = ["cruise"]
minutes = 1.0
"""
HUGE_FLEET = ("fleet.size: 10000000 vehicles would simulate ~6.8e9 samples, above the limit of 1e9 "
              "(set fleet.allow_large = true to run it anyway)")


def fleet(size: int, extra: str = ""):
    """The smoke config with a fleet of ``size`` vehicles appended (``extra``: more [fleet] keys)."""
    return lambda text: text + FLEET.replace("{size}", str(size)).replace("[fleet]\n", "[fleet]\n" + extra, 1)


def sub(*pairs: str):
    """A config transform replacing old → new (each old must occur) in the smoke config."""
    def edit(text: str) -> str:
        for old, new in zip(pairs[::2], pairs[1::2]):
            assert old in text, old
            text = text.replace(old, new, 1)
        return text
    return edit


def csv_profile(extra: str = "", path: str = "leader.csv"):
    """The smoke config with its cruise profile read from a CSV beside it."""
    return sub(CRUISE, f'[profiles.cruise]\nkind = "csv"\npath = "{path}"{extra}')


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A tmp folder with a SUMO cache and the earlier results of one smoke run."""
    root = tmp_path_factory.mktemp("badinput")
    env = {"DRIVEFED_RESULTS": str(root / "results"), "DRIVEFED_CACHE": str(root / "cache")}
    done = run_cli([*GENERATE, SMOKE], env=env)
    assert done.code == 0, done.stderr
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


# (id, config transform, names the error line must contain). Every config is written as
# <case>/smoke.toml: a run that passed would replace the earlier smoke results.
CONFIG_CASES = [
    ("toml_syntax", sub("seed = 3", "seed = = 3"), ["not valid TOML"]),
    ("toml_not_utf8", lambda t: t.encode() + b"# caf\xe9\n", ["not valid TOML"]),
    ("unknown_top_key", lambda t: 'colour = "red"\n' + t, ["colour", "unknown key"]),
    ("seed_negative", sub("seed = 3", "seed = -3"), ["seed", ">= 0"]),
    ("seed_float", sub("seed = 3", "seed = 3.5"), ["seed"]),
    ("seed_string", sub("seed = 3", 'seed = "three"'), ["seed"]),
    ("step_zero", sub("step_length = 0.1", "step_length = 0"), ["step_length", "> 0"]),
    ("step_string", sub("step_length = 0.1", 'step_length = "abc"'), ["step_length", "number"]),
    ("step_nan", sub("step_length = 0.1", "step_length = nan"), ["step_length", "finite"]),
    ("step_too_long", sub("step_length = 0.1", "step_length = 2.0"), ["step_length", "<= 1"]),
    ("step_below_sumo", sub("step_length = 0.1", "step_length = 0.0005"), ["step_length", "0.001"]),
    ("step_not_whole_ms", sub("step_length = 0.1", "step_length = 0.0015"), ["step_length", "milliseconds"]),
    ("profiles_missing", lambda t: "seed = 1\n", ["profiles", "missing"]),
    ("profiles_empty", lambda t: "[profiles]\n[classes.a]\n[vehicles.b]\n", ["profiles", "at least one"]),
    ("kind_unknown", sub('kind = "cruise"', 'kind = "warp"'), ["profiles.cruise.kind"]),
    ("required_missing", sub("speed = 10.0\n", ""), ["profiles.cruise.speed", "missing"]),
    ("profile_unknown_key", sub("duration = 3.0", "duration = 3.0\nlength = 4"), ["profiles.cruise.length", "unknown key"]),
    ("speed_negative", sub("speed = 10.0", "speed = -1.0"), ["profiles.cruise.speed", ">= 0"]),
    ("speed_bool", sub("speed = 10.0", "speed = true"), ["profiles.cruise.speed", "number"]),
    ("speed_string", sub("speed = 10.0", 'speed = "fast"'), ["profiles.cruise.speed", "number"]),
    ("speed_above_road", sub("speed = 10.0", "speed = 100.0"), ["profiles.cruise.speed", "70"]),
    ("speed_high_above_road", sub("speed_high = 10.0", "speed_high = 100.0"), ["profiles.wave.speed_high", "70"]),
    ("duration_zero", sub("duration = 3.0", "duration = 0.0"), ["profiles.cruise.duration", "> 0"]),
    ("duration_one_sample", sub("duration = 3.0", "duration = 0.1"), ["profiles.cruise.duration", "2 samples"]),
    ("duration_exhausts_memory", sub("duration = 3.0", "duration = 1e12"), ["profiles.cruise.duration", "1000000"]),
    ("decel_wrong_order", sub("speed_end = 4.0", "speed_end = 12.0"), ["profiles.brake.speed_end"]),
    ("decel_ramp_too_long", sub("rate = 2.0", "rate = 0.1"), ["profiles.brake.duration"]),
    ("rate_zero", sub("rate = 2.0", "rate = 0.0"), ["profiles.brake.rate", "> 0"]),
    ("oscillation_low_above_high", sub("speed_low = 4.0", "speed_low = 12.0"), ["profiles.wave.speed_low"]),
    ("oscillation_too_long", sub("hold_low = 0.5", "hold_low = 50.0"), ["profiles.wave.duration"]),
    ("K_short", sub("K = [0.3, 0.6, -0.01]", "K = [0.3, 0.6]"), ["classes.acc.K"]),
    ("K_string", sub("K = [0.3, 0.6, -0.01]", 'K = "stiff"'), ["classes.acc.K"]),
    ("K_negative", sub("K = [0.3, 0.6, -0.01]", "K = [-0.3, 0.6, -0.01]"), ["classes.acc.K", ">= 0"]),
    ("K_zero", sub("K = [0.3, 0.6, -0.01]", "K = [0.0, 0.0, -0.01]"), ["classes.acc.K", "both be 0"]),
    ("k_a_one", sub("K = [0.3, 0.6, -0.01]", "K = [0.3, 0.6, 1.0]"), ["classes.acc.K[2]", "< 1"]),
    ("K_nan", sub("K = [0.3, 0.6, -0.01]", "K = [nan, 0.6, -0.01]"), ["classes.acc.K[0]", "finite"]),
    ("tau_zero", sub("tau = 1.5", "tau = 0.0"), ["classes.acc.tau", "> 0"]),
    ("delta_negative", sub("delta = 5.0", "delta = -1.0"), ["classes.acc.delta", ">= 0"]),
    ("a_min_positive", sub("a_min = -4.0", "a_min = 1.0"), ["classes.acc.a_min", "< 0"]),
    ("a_max_negative", sub("a_max = 2.5", "a_max = -2.5"), ["classes.acc.a_max", "> 0"]),
    ("class_key_missing", sub("tau = 1.5\n", ""), ["classes.acc.tau", "missing"]),
    ("class_unknown_key", sub("tau = 1.5", "tau = 1.5\nmass = 1500"), ["classes.acc.mass", "unknown key"]),
    ("noise_negative", sub("noise_gap = 0.1", "noise_gap = -0.1"), ["classes.acc.noise_gap", ">= 0"]),
    ("lag_negative", sub("actuator_lag = 0.2", "actuator_lag = -0.2"), ["classes.acc.actuator_lag", ">= 0"]),
    ("class_undefined", sub('class = "acc"', 'class = "bus"'), ["vehicles.a1.class", "'bus'"]),
    ("train_empty", sub('train = ["cruise", "brake"]', "train = []"), ["vehicles.a1.train", "at least one"]),
    ("train_undefined", sub('train = ["cruise", "brake"]', 'train = ["cruise", "fly"]'), ["vehicles.a1.train", "'fly'"]),
    ("train_twice", sub('train = ["cruise", "brake"]', 'train = ["cruise", "cruise"]'), ["vehicles.a1.train", "twice"]),
    ("train_not_list", sub('train = ["cruise", "brake"]', 'train = "cruise"'), ["vehicles.a1.train", "list"]),
    ("vehicle_unknown_key", sub('class = "acc"', 'class = "acc"\ncolor = "red"'), ["vehicles.a1.color", "unknown key"]),
    ("vehicle_not_table", sub(A1, "[vehicles]\na1 = 3"), ["vehicles.a1", "table"]),
    ("name_250_chars", sub("[vehicles.a1]", f"[vehicles.{'v' * 250}]"), ["vehicles.vvvv", "limit is 64"]),
    ("name_space", sub("[vehicles.a1]", '[vehicles."a 1"]'), ["vehicles.a 1", "bad name"]),
    ("name_not_ascii", sub("[vehicles.a1]", '[vehicles."fahrzeug_\u00fc"]'), ["vehicles.fahrzeug_\u00fc", "ASCII"]),
    ("name_double_underscore", sub("[vehicles.a1]", "[vehicles.a__1]"), ["vehicles.a__1", "single '_'"]),
    ("name_leading_dot", sub("[vehicles.a1]", '[vehicles.".a1"]'), ["vehicles..a1", "start with"]),
    ("name_trailing_underscore", sub("[vehicles.a1]", "[vehicles.a1_]"), ["vehicles.a1_", "end with '_'"]),
    ("name_path", sub("[vehicles.a1]", '[vehicles."../a1"]'), ["vehicles.../a1", "bad name"]),
    ("profile_name_bad", sub("[profiles.cruise]", '[profiles."cruise ride"]'), ["profiles.cruise ride", "bad name"]),
    ("profile_name_leading_underscore", sub("[profiles.cruise]", "[profiles._cruise]"), ["profiles._cruise", "bad name"]),
    ("class_name_bad", sub("[classes.acc]", '[classes."acc/1"]'), ["classes.acc/1", "bad name"]),
    ("test_undefined", sub('test = ["wave"]', 'test = ["storm"]'), ["test", "'storm'"]),
    ("test_not_list", sub('test = ["wave"]', 'test = "wave"'), ["test", "list"]),
    ("description_not_string", lambda t: "description = 3\n" + t, ["description", "string"]),
    ("model_not_table", lambda t: "model = 3\n" + t, ["model", "table"]),
    # the work of a fleet is estimated before it is drawn (10^7 vehicles alone would take an hour to draw)
    ("fleet_too_much_work", fleet(10_000_000), [HUGE_FLEET]),
    ("fleet_too_many_vehicles", fleet(200_000), ["fleet.size: 200000 vehicles, above the limit of 100000 vehicles",
                                                 "samples", "fleet.allow_large = true"]),
    ("fleet_allow_large_not_bool", fleet(10, "allow_large = 1\n"), ["fleet.allow_large", "true or false"]),
]

LEADER_OK = "time,speed\n0,10\n1,10\n2,10\n3,10\n"
# (id, config transform, leader.csv content (str/bytes) or None for none, names)
CSV_CASES = [
    ("csv_no_time_column", csv_profile(), "t,speed\n0,10\n1,10\n", ["leader.csv", "row 1", "'time'"]),
    ("csv_no_speed_column", csv_profile(), "time,v\n0,10\n1,10\n", ["leader.csv", "row 1", "'speed'"]),
    ("csv_custom_column_missing", csv_profile('\nspeed_column = "v_lead"'), LEADER_OK, ["leader.csv", "'v_lead'"]),
    ("csv_empty", csv_profile(), "", ["leader.csv", "empty file"]),
    ("csv_nan", csv_profile(), "time,speed\n0,10\n1,nan\n2,10\n", ["leader.csv", "row 3", "NaN"]),
    ("csv_inf", csv_profile(), "time,speed\n0,10\n1,10\n2,inf\n", ["leader.csv", "row 4"]),
    ("csv_not_a_number", csv_profile(), "time,speed\n0,10\n1,fast\n", ["leader.csv", "row 3", "not a number"]),
    ("csv_short_row", csv_profile(), "time,speed\n0,10\n1\n2,10\n", ["leader.csv", "row 3"]),
    ("csv_time_backwards", csv_profile(), "time,speed\n0,10\n2,10\n1,10\n", ["leader.csv", "row 4", "not after"]),
    ("csv_time_repeated", csv_profile(), "time,speed\n0,10\n1,10\n1,10\n", ["leader.csv", "row 4", "not after"]),
    ("csv_negative_speed", csv_profile(), "time,speed\n0,10\n1,-2\n", ["leader.csv", "row 3", "negative"]),
    ("csv_one_row", csv_profile(), "time,speed\n0,10\n", ["leader.csv", "at least 2 data rows"]),
    ("csv_not_utf8", csv_profile(), b"time,speed\n0,10\n1,1\xff0\n", ["leader.csv", "row 3", "UTF-8"]),
    ("csv_utf16", csv_profile(), LEADER_OK.encode("utf-16"), ["leader.csv", "row 1", "UTF-8"]),
    ("csv_speed_above_road", csv_profile(), "time,speed\n0,10\n1,100\n", ["leader.csv", "row 3", "70"]),
    ("csv_span_exhausts_memory", csv_profile(), "time,speed\n0,10\n1e9,10\n",
     ["leader.csv", "1000000", "profiles.cruise.duration"]),
    ("csv_duration_beyond_recording", csv_profile("\nduration = 50.0"), LEADER_OK, ["leader.csv", "spans 3"]),
    ("csv_duration_exhausts_memory", csv_profile("\nduration = 1e12"), LEADER_OK, ["profiles.cruise.duration", "1000000"]),
    ("csv_path_is_folder", csv_profile(), "<folder>", ["profiles.cruise.path", "leader.csv", "is a folder"]),
    ("csv_file_missing", csv_profile(), None, ["profiles.cruise.path", "leader.csv", "file not found"]),
    ("csv_path_empty", csv_profile(path=""), None, ["profiles.cruise.path", "non-empty"]),
]


def write_case(root: Path, name: str, transform, leader=None) -> Path:
    folder = case_dir(root, name)
    text = transform(TEXT)
    config = folder / "smoke.toml"
    config.write_bytes(text if isinstance(text, bytes) else text.encode())
    if leader == "<folder>":
        (folder / "leader.csv").mkdir()
    elif leader is not None:
        (folder / "leader.csv").write_bytes(leader if isinstance(leader, bytes) else leader.encode())
    return config


@pytest.mark.parametrize("name, transform, names", CONFIG_CASES, ids=[c[0] for c in CONFIG_CASES])
def test_bad_config(earlier, name, transform, names):
    root, _, results, before = earlier
    config = write_case(root, name, transform)
    outcome = run_inprocess(sim_main, ["generate", str(config)])
    check_failure(outcome, 2, [config, *names], before=before, results=results)


@pytest.mark.parametrize("name, transform, leader, names", CSV_CASES, ids=[c[0] for c in CSV_CASES])
def test_bad_leader_csv(earlier, name, transform, leader, names):
    root, _, results, before = earlier
    config = write_case(root, name, transform, leader)
    outcome = run_inprocess(sim_main, ["generate", str(config)])
    check_failure(outcome, 2, names, before=before, results=results)


def test_config_missing_or_a_folder(earlier):
    root, _, results, before = earlier
    folder = case_dir(root, "config_paths")
    check_failure(run_inprocess(sim_main, ["generate", str(folder / "nope.toml")]), 2,
                  ["nope.toml", "cannot read config"], before=before, results=results)
    (folder / "dir.toml").mkdir()
    check_failure(run_inprocess(sim_main, ["generate", str(folder / "dir.toml")]), 2,
                  ["dir.toml", "Is a directory"], before=before, results=results)


def test_two_configs_of_one_experiment(earlier):
    root, _, results, before = earlier
    one, two = case_dir(root, "twin1") / "smoke.toml", case_dir(root, "twin2") / "smoke.toml"
    one.write_text(TEXT)
    two.write_text(TEXT)
    check_failure(run_inprocess(sim_main, ["generate", str(one), str(two)]), 2,
                  ["two configs", "smoke"], before=before, results=results)


def test_leader_csv_with_a_bom_is_accepted(tmp_path):
    """Excel writes a UTF-8 BOM before the header: the profile reads as without it."""
    from sim.config.experiment import load_config
    from sim.sumo.profiles import leader_speeds

    config = write_case(tmp_path, "bom", csv_profile())
    (config.parent / "leader.csv").write_bytes(b"\xef\xbb\xbf" + LEADER_OK.encode())
    cfg = load_config(config)
    speeds = leader_speeds(cfg.profiles["cruise"], cfg.step_length)
    assert speeds.size == 31 and np.all(speeds == 10.0)


# --- real processes: exit codes, disks, SUMO, signals -----------------------------------

@pytest.mark.parametrize("name, transform, names", [
    ("toml_syntax", sub("seed = 3", "seed = = 3"), ["not valid TOML"]),
    ("name_250_chars", sub("[vehicles.a1]", f"[vehicles.{'v' * 250}]"), ["limit is 64"]),
    ("speed_above_road", sub("speed = 10.0", "speed = 100.0"), ["profiles.cruise.speed"]),
], ids=["process_toml_syntax", "process_name_250_chars", "process_speed_above_road"])
def test_bad_config_process(earlier, name, transform, names):
    root, env, results, before = earlier
    config = write_case(root, "process_" + name, transform)
    check_failure(run_cli([*GENERATE, config], env=env), 2, [config, *names], before=before, results=results)


def test_huge_fleet_refused_before_it_is_drawn(earlier):
    """`[fleet] size = 10000000`: exit 2 at once (the whole process in seconds), one line with the estimate."""
    root, env, results, before = earlier
    config = write_case(root, "process_huge_fleet", fleet(10_000_000))
    start = time.monotonic()
    outcome = run_cli([*GENERATE, config], env=env, timeout=60)
    elapsed = time.monotonic() - start
    check_failure(outcome, 2, [f"{config}: {HUGE_FLEET}"], before=before, results=results)
    assert elapsed < 20, f"{elapsed:.1f} s: was the fleet drawn?"


def test_read_only_experiment_folder(earlier):
    """results/smoke read-only: the data folder cannot be replaced; exit 1 naming it."""
    _, env, results, before = earlier
    outcome = run_cli([*GENERATE, SMOKE], env=env, read_only=[results / "smoke"])
    check_failure(outcome, 1, [results / "smoke" / "data", READ_ONLY_REASON], before=before, results=results)


def test_read_only_results_folder_new_experiment(earlier):
    """A new experiment under a read-only results folder: exit 1 naming its folder; smoke untouched."""
    root, env, results, before = earlier
    config = case_dir(root, "fresh") / "fresh.toml"
    config.write_text(TEXT)
    outcome = run_cli([*GENERATE, config], env=env, read_only=[results])
    check_failure(outcome, 1, [results / "fresh" / "data", READ_ONLY_REASON], before=before, results=results)


def test_results_folder_is_a_file(earlier):
    root, env, results, before = earlier
    regular = case_dir(root, "results_file") / "results"
    regular.write_text("not a folder\n")
    outcome = run_cli([*GENERATE, SMOKE], env={**env, "DRIVEFED_RESULTS": str(regular)})
    check_failure(outcome, 1, [regular / "smoke" / "data", "Not a directory"], before=before, results=results)
    assert regular.read_text() == "not a folder\n"


def test_results_folder_below_a_file(earlier):
    root, env, results, before = earlier
    regular = case_dir(root, "results_below_file") / "file"
    regular.write_text("x")
    outcome = run_cli([*GENERATE, SMOKE], env={**env, "DRIVEFED_RESULTS": str(regular / "sub")})
    check_failure(outcome, 1, [regular / "sub" / "smoke" / "data", "Not a directory"], before=before, results=results)


def test_file_size_limit(earlier):
    """A full disk, as ``ulimit -f``: a dataset file cannot be written; exit 1, nothing left behind."""
    _, env, results, before = earlier
    outcome = run_cli([*GENERATE, SMOKE], env=env, file_size=2000)
    check_failure(outcome, 1, [results / "smoke" / "data", "File too large"], before=before, results=results)


def test_empty_results_variable_means_results_folder(workspace):
    """``DRIVEFED_RESULTS=`` is treated as unset: ./results, never the working directory itself."""
    root, env = workspace
    cwd = case_dir(root, "empty_env")
    done = run_cli([*GENERATE, SMOKE], env={**env, "DRIVEFED_RESULTS": ""}, cwd=cwd)
    assert done.code == 0, done.stderr
    assert [p.name for p in cwd.iterdir()] == ["results"]
    assert (cwd / "results" / "smoke" / "data" / "manifest.json").is_file()


def test_sumo_start_failure_shows_sumos_message(earlier):
    """A corrupt cached road network: SUMO's own message (file, line) on the one error line, exit 1."""
    root, env, results, before = earlier
    cache = case_dir(root, "bad_cache")
    scratch = {**env, "DRIVEFED_CACHE": str(cache), "DRIVEFED_RESULTS": str(root / "bad_cache_results")}
    assert run_cli([*GENERATE, SMOKE], env=scratch).code == 0  # builds the networks this run uses
    nets = sorted((cache / "sumo").glob("*.net.xml"))
    assert nets
    for net in nets:
        net.write_text("garbage\n")
    outcome = run_cli([*GENERATE, SMOKE], env={**env, "DRIVEFED_CACHE": str(cache)})
    check_failure(outcome, 1, ["SUMO failed to start", nets[0].name, "invalid document structure"],
                  before=before, results=results)


@pytest.mark.parametrize("sig, code, word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")],
                         ids=["sigint", "sigterm"])
def test_signal_during_generate(earlier, sig, code, word):
    """A signal while SUMO runs: one line, exit 130/143, no traceback, no staging folder left."""
    root, env, results, before = earlier
    config = write_case(root, f"signal_{code}", sub("duration = 3.0", "duration = 20000.0"))
    outcome = run_cli([*GENERATE, config], env=env, signal=sig, signal_after="scenarios", signal_delay=1.0)
    check_failure(outcome, code, [word], before=before, results=results)


def test_write_error_is_an_oserror_naming_the_target(tmp_path):
    """sim.base.atomic.WriteError: an OSError whose one-line str names the path asked for and the reason."""
    from sim.base.atomic import WriteError, replace_folder, write_atomic

    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(WriteError) as caught:
        write_atomic(blocker / "metrics.json", "{}")
    exc = caught.value
    assert isinstance(exc, OSError) and exc.filename == str(blocker / "metrics.json")
    assert str(exc) == f"cannot write {blocker / 'metrics.json'}: Not a directory ({blocker})"

    def fill(staging: Path) -> None:
        (staging / "a.csv").write_text("new")
        raise FileNotFoundError(2, "No such file or directory", str(staging / "b.csv"))

    replace_folder(tmp_path / "data", lambda d: (d / "a.csv").write_text("old"))
    with pytest.raises(WriteError, match=r"cannot write .*/data: No such file or directory$"):
        replace_folder(tmp_path / "data", fill)
    assert (tmp_path / "data" / "a.csv").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "file"]
