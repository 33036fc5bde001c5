"""Config parsing: a valid file round-trips; every bad input names the file and the key."""
from __future__ import annotations

import pytest

from sim.config.experiment import ConfigError, load_config

BASE = """\
seed = 5
step_length = 0.1
test = ["wave"]

[profiles.flat]
kind = "cruise"
speed = 12.0
duration = 4.0

[profiles.wave]
kind = "oscillation"
speed_high = 12.0
speed_low = 6.0
decel_rate = 2.0
accel_rate = 1.5
cruise_before = 1.0
hold_low = 1.0
duration = 10.0

[classes.acc]
K = [0.3, 0.6, -0.01]
tau = 1.5
delta = 5.0
a_min = -4.0
a_max = 2.5

[vehicles.car1]
class = "acc"
train = ["flat"]

[model]
kind = "gp"
[federated]
rounds = 3
"""


def test_valid_config_parses_into_typed_values(write_config):
    cfg = load_config(write_config(BASE, "myexp"))
    assert cfg.name == "myexp" and cfg.seed == 5 and cfg.step_length == 0.1
    assert cfg.test == ("wave",)
    assert cfg.classes["acc"].K == (0.3, 0.6, -0.01) and cfg.classes["acc"].actuator_lag == 0.0
    assert cfg.vehicles["car1"].class_name == "acc" and cfg.vehicles["car1"].train == ("flat",)
    assert cfg.profiles["wave"].get("decel_rate") == 2.0
    assert cfg.extra == {"model": {"kind": "gp"}, "federated": {"rounds": 3}}
    assert cfg.pairs() == [("car1", "flat", ("train",)), ("car1", "wave", ("test",))]
    assert len(cfg.config_hash) == 64


def test_hash_changes_with_content_not_with_formatting(write_config):
    a = load_config(write_config(BASE, "a")).config_hash
    b = load_config(write_config(BASE.replace("seed = 5", "seed   =   5  # same"), "b")).config_hash
    c = load_config(write_config(BASE.replace("seed = 5", "seed = 6"), "c")).config_hash
    assert a == b != c


def test_a_scenario_both_trained_and_tested_is_one_pair_with_both_roles(write_config):
    cfg = load_config(write_config(BASE.replace('train = ["flat"]', 'train = ["wave"]')))
    assert cfg.pairs() == [("car1", "wave", ("train", "test"))]


# (replace this, with that) -> the dotted key the message must name, and a phrase of it
ERRORS = [
    (("seed = 5", "seed = 5\ncolour = 1"), "colour", "unknown key"),
    (("tau = 1.5", "tau = 1.5\nfoo = 2"), "classes.acc.foo", "unknown key"),
    (("duration = 4.0", "duration = 4.0\nwidth = 3"), "profiles.flat.width", "unknown key"),
    (('class = "acc"', 'class = "acc"\ncolor = "red"'), "vehicles.car1.color", "unknown key"),
    (("tau = 1.5", 'tau = "1.5"'), "classes.acc.tau", "must be a number"),
    (("tau = 1.5", "tau = true"), "classes.acc.tau", "must be a number"),
    (("seed = 5", "seed = 1.5"), "seed", "integer"),
    (("seed = 5", "seed = -1"), "seed", "integer"),
    (("step_length = 0.1", "step_length = 0"), "step_length", "> 0"),
    (("tau = 1.5", "tau = -1.5"), "classes.acc.tau", "> 0"),
    (("delta = 5.0", "delta = -1.0"), "classes.acc.delta", ">= 0"),
    (("a_min = -4.0", "a_min = 0.0"), "classes.acc.a_min", "< 0"),
    (("a_min = -4.0", "a_min = 1.0"), "classes.acc.a_min", "< 0"),
    (("a_max = 2.5", "a_max = -1.0"), "classes.acc.a_max", "> 0"),
    (("K = [0.3, 0.6, -0.01]", "K = [0.3, 0.6]"), "classes.acc.K", "3 numbers"),
    (("K = [0.3, 0.6, -0.01]", "K = [0.3, 0.6, 1.0]"), "classes.acc.K[2]", "k_a must be < 1"),
    (("K = [0.3, 0.6, -0.01]", "K = [-0.3, 0.6, 0.0]"), "classes.acc.K", ">= 0"),
    (("K = [0.3, 0.6, -0.01]", 'K = [0.3, "x", 0.0]'), "classes.acc.K[1]", "must be a number"),
    (("a_max = 2.5", "a_max = 2.5\nactuator_lag = -0.1"), "classes.acc.actuator_lag", ">= 0"),
    (("a_max = 2.5", "a_max = 2.5\nnoise_gap = -0.1"), "classes.acc.noise_gap", ">= 0"),
    (("delta = 5.0\n", ""), "classes.acc.delta", "missing"),
    (('train = ["flat"]', 'train = ["nowhere"]'), "vehicles.car1.train", "'nowhere' is not defined"),
    (('train = ["flat"]', "train = []"), "vehicles.car1.train", "at least one"),
    (('train = ["flat"]', 'train = "flat"'), "vehicles.car1.train", "list of profile names"),
    (('test = ["wave"]', 'test = ["wave", "storm"]'), "test", "'storm' is not defined"),
    (('class = "acc"', 'class = "bus"'), "vehicles.car1.class", "'bus' is not defined"),
    (('[vehicles.car1]\nclass = "acc"\ntrain = ["flat"]\n', "[vehicles]\n"), "vehicles", "at least one"),
    (('[vehicles.car1]\nclass = "acc"\ntrain = ["flat"]\n', ""), "vehicles", "missing"),
    (('kind = "cruise"', 'kind = "teleport"'), "profiles.flat.kind", "must be one of"),
    (("speed = 12.0\n", ""), "profiles.flat.speed", "missing"),
    (("speed = 12.0", "speed = -3.0"), "profiles.flat.speed", ">= 0"),
    (("duration = 4.0", "duration = 0.0"), "profiles.flat.duration", "> 0"),
    (("duration = 4.0", "duration = 0.1"), "profiles.flat.duration", "at least 2 samples"),
    (("speed_low = 6.0", "speed_low = 13.0"), "profiles.wave.speed_low", "< speed_high"),
    (("duration = 10.0", "duration = 8.0"), "profiles.wave.duration", "ends at 9 s"),
    (("[model]\nkind", "[model.x]\nkind"), None, None),  # nested raw tables are fine: not an error
    (("seed = 5", "replay = 3\nseed = 5"), "replay", "must be a table"),
    (("[vehicles.car1]", "[vehicles.car__1]"), "vehicles.car__1", "single '_'"),
]


@pytest.mark.parametrize("change,key,phrase", ERRORS, ids=[f"{k}:{p}" for _, k, p in ERRORS])
def test_bad_config_names_file_and_key(write_config, change, key, phrase):
    old, new = change
    assert old in BASE
    path = write_config(BASE.replace(old, new, 1))
    if key is None:
        load_config(path)
        return
    with pytest.raises(ConfigError) as err:
        load_config(path)
    message = str(err.value)
    assert message.startswith(f"{path}: {key}: "), message
    assert phrase in message, message


def test_decel_ramp_must_fit_and_go_down(write_config):
    text = BASE.replace('kind = "cruise"\nspeed = 12.0',
                        'kind = "decel"\nspeed_start = 12.0\nspeed_end = 2.0\nrate = 1.0\nstart = 1.0')
    with pytest.raises(ConfigError, match=r"profiles\.flat\.duration: the ramp ends at 11 s"):
        load_config(write_config(text))
    with pytest.raises(ConfigError, match=r"profiles\.flat\.speed_end: decel needs speed_end < speed_start"):
        load_config(write_config(text.replace("speed_end = 2.0", "speed_end = 14.0")))


def test_not_toml_and_missing_file(write_config, tmp_path):
    path = write_config("seed = = 3")
    with pytest.raises(ConfigError, match=f"^{path}: not valid TOML"):
        load_config(path)
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "absent.toml")


def test_csv_profile_path_is_relative_to_the_config(write_config, tmp_path):
    (tmp_path / "rec.csv").write_text("time,speed\n0,10\n1,11\n")
    text = BASE.replace('kind = "cruise"\nspeed = 12.0\nduration = 4.0', 'kind = "csv"\npath = "rec.csv"')
    cfg = load_config(write_config(text))
    assert cfg.profiles["flat"].get("path") == tmp_path / "rec.csv"
    with pytest.raises(ConfigError, match=r"profiles\.flat\.path: file not found"):
        load_config(write_config(text.replace("rec.csv", "gone.csv")))
