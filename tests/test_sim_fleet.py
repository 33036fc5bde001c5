"""Sampled fleets ([fleet] in sim.config.experiment via sim.datasets.fleet): shares, bounds, seeding, derived profiles, errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from sim.__main__ import main
from sim.config.experiment import ConfigError, VehicleClass, load_config
from sim.datasets.fleet import RepeatProfile
from sim.sumo.native import NativeClass
from sim.sumo.profiles import leader_speeds
from conftest import REPO

FLEET = """
seed = 1
test = ["wave"]
[profiles.wave]
kind = "oscillation"
speed_high = 12.0
speed_low = 6.0
decel_rate = 1.5
accel_rate = 1.5
cruise_before = 1.0
hold_low = 1.0
duration = 12.0
[profiles.brake]
kind = "decel"
speed_start = 12.0
speed_end = 6.0
rate = 2.0
start = 1.0
duration = 6.0
[profiles.cruise]
kind = "cruise"
speed = 10.0
duration = 5.0
[fleet]
size = {size}
seed = 5
[fleet.families.cautious]
share = 0.5
k_s = { uniform = [0.05, 0.3] }
k_v = { uniform = [0.4, 0.8] }
k_a = 0.0
tau = { normal = [1.8, 0.2], min = 1.5, max = 2.2 }
delta = { lognormal = [1.6, 0.1] }
a_min = { choice = [-4.0, -5.0] }
a_max = 2.5
[fleet.families.idm]
share = 0.3
model = "sumo"
car_follow_model = "IDM"
accel = { uniform = [1.0, 2.0] }
tau = { uniform = [1.0, 1.6] }
[fleet.families.acc]
share = 0.2
model = "sumo"
car_follow_model = "ACC"
speedControlGain = { uniform = [-0.5, -0.3] }
[fleet.scenarios]
train = { draw = 2, from = ["wave", "brake", "cruise"] }
minutes = { uniform = [0.1, 0.4] }
"""


def test_fleet_expands_into_ordinary_classes_and_vehicles(write_config):
    cfg = load_config(write_config(FLEET.replace("{size}", "40")))
    fams = dict(cfg.fleet.vehicle_family)
    assert len(cfg.vehicles) == 40 == len(fams)
    counts = {f: sum(v == f for v in fams.values()) for f in ("cautious", "idm", "acc")}
    assert counts == {"cautious": 20, "idm": 12, "acc": 8}
    for name, spec in cfg.vehicles.items():
        vc = cfg.vehicle_class(name)
        assert spec.class_name == name and len(spec.train) == 2 and len(set(spec.train)) == 2
        if fams[name] == "cautious":
            assert isinstance(vc, VehicleClass)
            assert 0.05 <= vc.k_s <= 0.3 and 0.4 <= vc.k_v <= 0.8 and 1.5 <= vc.tau <= 2.2
            assert vc.a_min in (-4.0, -5.0) and vc.delta > 0 and vc.a_max == 2.5
        else:
            assert isinstance(vc, NativeClass) and vc.car_follow_model == {"idm": "IDM", "acc": "ACC"}[fams[name]]
        for scenario in spec.train:  # derived profiles: every scenario S whole seconds, the minutes split in two
            prof = cfg.profiles[scenario]
            assert isinstance(prof, RepeatProfile) and 0.1 * 60 / 2 - 0.5 <= prof.duration <= 0.4 * 60 / 2 + 0.5
    # the draws spread: not one value for everybody
    assert len({cfg.vehicle_class(v).k_s for v in fams if fams[v] == "cautious"}) == 20
    assert len({cfg.vehicle_class(v).get("accel") for v in fams if fams[v] == "idm"}) == 12
    # shares: largest remainder (7 * 0.5 = 3.5, 7 * 0.3 = 2.1, 7 * 0.2 = 1.4 -> 4, 2, 1)
    small = load_config(write_config(FLEET.replace("{size}", "7"), "small"))
    assert [c for _, _, _, c in small.fleet.families] == [4, 2, 1]


def test_same_config_same_fleet_other_seed_other_fleet(write_config):
    a = load_config(write_config(FLEET.replace("{size}", "30"), "a"))
    b = load_config(write_config(FLEET.replace("{size}", "30"), "b"))
    c = load_config(write_config(FLEET.replace("{size}", "30").replace("seed = 5", "seed = 6"), "c"))
    assert a.classes == b.classes and a.vehicles == b.vehicles
    assert {n: p.as_dict() for n, p in a.profiles.items()} == {n: p.as_dict() for n, p in b.profiles.items()}
    assert a.classes != c.classes
    # a vehicle's draws do not depend on the fleet's size (its own generator)
    bigger = load_config(write_config(FLEET.replace("{size}", "60"), "d"))
    assert bigger.classes["cautious-000"] == a.classes["cautious-000"]


def test_fleet_datasets_byte_identical_and_manifest_lists_classes(tmp_path, monkeypatch, write_config):
    path = write_config(FLEET.replace("{size}", "10"), "fl")
    outs = []
    for i, jobs in enumerate(("1", "2")):
        monkeypatch.setenv("DRIVEFED_RESULTS", str(tmp_path / f"r{i}"))
        assert main(["generate", "--jobs", jobs, str(path)]) == 0
        data = tmp_path / f"r{i}" / "fl" / "data"
        outs.append({p.name: p.read_bytes() for p in data.iterdir()})
    assert outs[0] == outs[1]
    manifest = json.loads(outs[0]["manifest.json"])
    cfg = load_config(path)
    assert manifest["classes"] == {n: c.as_dict() for n, c in cfg.classes.items()} and len(manifest["classes"]) == 10
    assert manifest["fleet"]["vehicle_family"] == dict(cfg.fleet.vehicle_family)
    assert manifest["fleet"]["families"]["idm"] == {"share": 0.3, "model": "sumo", "vehicles": 3}
    for name, spec in cfg.vehicles.items():
        for s in spec.train:
            assert manifest["files"][f"{name}__{s}.csv"]["rows"] == round(cfg.profiles[s].duration / 0.1)
            assert manifest["scenarios"][s]["kind"] == "repeat"


def test_repeat_profile_crops_and_mirrors(write_config):
    cfg = load_config(write_config(FLEET.replace("{size}", "4").replace("minutes = { uniform = [0.1, 0.4] }",
                                                                          "minutes = 0.4"), "rep"))
    prof = cfg.profiles["brake-12s"]  # 0.4 min over 2 scenarios = 12 s of a 6 s profile
    base = leader_speeds(cfg.profiles["brake"], 0.1)
    v = leader_speeds(prof, 0.1)
    assert v.size == 120 and base.size == 60
    np.testing.assert_array_equal(v[:60], base)
    np.testing.assert_array_equal(v[60:119], base[-2::-1])  # then backwards, the turning sample once
    assert np.abs(np.diff(v)).max() <= np.abs(np.diff(base)).max() + 1e-12  # continuous
    crop = load_config(write_config(FLEET.replace("{size}", "4").replace("minutes = { uniform = [0.1, 0.4] }",
                                                                           "minutes = 0.1"), "crop"))
    np.testing.assert_array_equal(leader_speeds(crop.profiles["wave-3s"], 0.1),
                                  leader_speeds(cfg.profiles["wave"], 0.1)[:30])


@pytest.mark.parametrize("old, new, key, words", [
    ("k_s = { uniform = [0.05, 0.3] }", "k_s = { uniform = [0.3, 0.05] }", r"fleet.families.cautious.k_s.uniform",
     "low < high"),
    ("k_s = { uniform = [0.05, 0.3] }", "k_s = { gamma = [1, 2] }", r"fleet.families.cautious.k_s",
     "exactly one of uniform, normal, lognormal, choice"),
    ("tau = { normal = [1.8, 0.2], min = 1.5, max = 2.2 }", "tau = { normal = [1.8, -0.2] }",
     r"fleet.families.cautious.tau.normal\[1\]", "sigma must be > 0"),
    ("tau = { normal = [1.8, 0.2], min = 1.5, max = 2.2 }", "tau = { normal = [1.8, 0.2], min = 9.0, max = 9.1 }",
     r"fleet.families.cautious.tau", "min/max keep almost none"),
    ("tau = { normal = [1.8, 0.2], min = 1.5, max = 2.2 }", "tau = { uniform = [1, 2], max = 3 }",
     r"fleet.families.cautious.tau.max", "unknown key"),
    ("a_min = { choice = [-4.0, -5.0] }", "a_min = { choice = [] }", r"fleet.families.cautious.a_min.choice",
     "non-empty list"),
    ("a_min = { choice = [-4.0, -5.0] }", "a_min = { choice = [1.0, 2.0] }", r"fleet.families.cautious",
     "drew an invalid class .*a_min: must be < 0"),
    ("share = 0.2\nmodel", "share = 0.3\nmodel", r"fleet.families", "shares must sum to 1"),
    ('speedControlGain = { uniform', 'sigma = { uniform', r"fleet.families.acc.sigma", "not a vType parameter"),
    ('car_follow_model = "ACC"', 'car_follow_model = "PWag"', r"fleet.families.acc.car_follow_model", "one of"),
    ("draw = 2", "draw = 4", r"fleet.scenarios.train.draw", r"integer in \[1, 3\]"),
    ('"cruise"] }', '"nope"] }', r"fleet.scenarios.train", "'nope' is not defined"),
    ("minutes = { uniform = [0.1, 0.4] }", "minutes = { uniform = [-1.0, -0.5] }", r"fleet.scenarios.minutes",
     "must be > 0"),
    ("size = {size}", "size = 0", r"fleet.size", "integer >= 1"),
])
def test_bad_fleet_is_a_config_error_naming_the_key(write_config, old, new, key, words):
    text = FLEET.replace(old, new).replace("{size}", "10")
    assert text != FLEET.replace("{size}", "10") or old == "size = {size}"
    with pytest.raises(ConfigError, match=rf"exp.toml: {key}: .*{words}|exp.toml: {key}: {words}"):
        load_config(write_config(text))


def _simulated_samples(exp) -> int:
    """Σ over the config's (vehicle, scenario) pairs of the profile's samples, after the draw."""
    return sum(leader_speeds(exp.profiles[s], exp.step_length).size
               for spec in exp.vehicles.values() for s in dict.fromkeys((*spec.train, *exp.test)))


def test_work_limit_refuses_before_the_draw_and_allow_large_opts_out(write_config, monkeypatch):
    """Above the cap a ConfigError names fleet.size and the estimate; fleet.allow_large = true draws it
    anyway and changes no dataset (left out of sim_hash)."""
    import sim.datasets.fleet
    text = FLEET.replace("{size}", "40")
    small = load_config(write_config(text))
    estimate = sim.datasets.fleet.estimated_samples(40, ["wave", "brake", "cruise"], 2, {"uniform": [0.1, 0.4]}, small.profiles,
                                           {}, ("wave",), small.step_length)
    exact = _simulated_samples(small)
    assert 0.8 < estimate / exact < 1.25  # minutes at the centre of its distribution
    monkeypatch.setattr(sim.datasets.fleet, "MAX_FLEET_SAMPLES", int(estimate) - 1)
    drawn = []
    monkeypatch.setattr(sim.datasets.fleet, "_vehicle_rng", lambda *a: drawn.append(a) or np.random.default_rng(0))
    with pytest.raises(ConfigError, match=rf"exp.toml: fleet.size: 40 vehicles would simulate ~{sim.datasets.fleet._sci(estimate)} "
                                          r"samples, above the limit of .*set fleet.allow_large = true"):
        load_config(write_config(text))
    assert drawn == []  # refused before any vehicle was drawn
    monkeypatch.undo()
    allowed = load_config(write_config(text.replace("[fleet]\n", "[fleet]\nallow_large = true\n")))
    assert allowed.vehicles == small.vehicles and allowed.sim_hash == small.sim_hash


def test_shipped_fleet_is_far_below_the_work_limits():
    import sim.datasets.fleet
    exp = load_config(REPO / "scenarios" / "exp4_fleet.toml")
    assert len(exp.vehicles) * 100 < sim.datasets.fleet.MAX_FLEET_VEHICLES
    assert _simulated_samples(exp) * 100 < sim.datasets.fleet.MAX_FLEET_SAMPLES
