"""SUMO's own car-following models as data sources (sim.sumo.native) and platoons (sim.sumo.batch, [platoons])."""
from __future__ import annotations

import csv
import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from conftest import wave

from sim.__main__ import main
from sim.sumo.batch import Member, Run, run_batch
from sim.config.experiment import ConfigError, load_config
from sim.sumo.controllers import LinearACC
from sim.sumo.engine import Follower, simulate
from sim.sumo.native import NATIVE_PARAMS, NativeClass
from sim.datasets.recorder import trajectory_csv

NATIVE = [NativeClass("acc", "ACC", (("speedControlGain", -0.4), ("tau", 1.2))),
          NativeClass("cacc", "CACC", (("speedControlGainCACC", -0.4),)),
          NativeClass("idm", "IDM", (("accel", 1.5), ("delta", 4.0), ("tau", 1.2))),
          NativeClass("krauss", "Krauss", (("sigma", 0.0),)),
          NativeClass("dawdle", "Krauss", (("sigma", 0.5),))]


def read_fcd(path):
    """{vehicle id: {"time", "speed", "pos", "acceleration"} arrays} from SUMO's FCD output."""
    out: dict[str, dict[str, list[float]]] = {}
    for _, el in ET.iterparse(path):
        if el.tag == "timestep":
            t = float(el.get("time"))
            for v in el.iter("vehicle"):
                d = out.setdefault(v.get("id"), {"time": [], "speed": [], "pos": [], "acceleration": []})
                d["time"].append(t)
                for key in ("speed", "pos", "acceleration"):
                    d[key].append(float(v.get(key)))
            el.clear()
    return {k: {c: np.array(x) for c, x in d.items()} for k, d in out.items()}


@pytest.mark.parametrize("batched", [True, False], ids=["one-instance", "solo"])
def test_native_trajectories_equal_sumo_fcd(tmp_path, batched):
    """Every native model's logged speed, acceleration, position and gap are SUMO's own (FCD, 6 decimals)."""
    vl = wave(high=15.0, low=3.0, rate=2.0)
    runs = [Run(c.name, vl, (Member(c.name, c, seed=11),)) for c in NATIVE]
    groups = [runs] if batched else [[r] for r in runs]
    for gi, group in enumerate(groups):
        fcd = tmp_path / f"fcd{gi}.xml"
        trajs = run_batch(group, step_length=0.1, fcd_output=fcd)
        sumo = read_fcd(fcd)
        for i, (run, traj) in enumerate(zip(group, trajs)):
            lead, me = sumo[f"v{2 * i}"], sumo[f"v{2 * i + 1}"]
            n = traj.time.size
            np.testing.assert_allclose(me["time"][:n], traj.time, atol=1e-9)
            np.testing.assert_allclose(traj.speed[:, 0], me["speed"][:n], atol=1.5e-6, err_msg=run.key)
            np.testing.assert_allclose(traj.accel[:, 0], me["acceleration"][:n], atol=1.5e-6, err_msg=run.key)
            np.testing.assert_allclose(traj.pos[:, 0], me["pos"][:n], atol=1.5e-6, err_msg=run.key)
            np.testing.assert_allclose(traj.gap[:, 0], lead["pos"][:n] - 5.0 - me["pos"][:n], atol=3e-6)
            np.testing.assert_allclose(traj.leader_speed, lead["speed"][:n], atol=1.5e-6)
            # SUMO drove it: not the leader's profile, not a constant-gap copy
            assert np.ptp(traj.gap[:, 0]) > 0.5 and np.abs(traj.speed[:, 0] - vl).max() > 0.1


def test_dawdling_krauss_depends_on_its_seed_only(tmp_path):
    """Krauss with sigma > 0 draws SUMO's random numbers: same seed same data, other seed other data."""
    vl = wave()
    make = lambda seed: run_batch([Run("d", vl, (Member("d", NATIVE[4], seed=seed),))], step_length=0.1)[0]
    a, b, c = make(5), make(5), make(6)
    assert np.array_equal(a.speed, b.speed) and not np.array_equal(a.speed, c.speed)


def test_native_config_parse_and_errors(write_config):
    base = """
        [profiles.wave]
        kind = "oscillation"
        speed_high = 10.0
        speed_low = 4.0
        decel_rate = 2.0
        accel_rate = 2.0
        cruise_before = 0.5
        hold_low = 0.5
        duration = 7.5
        [classes.idm]
        model = "sumo"
        car_follow_model = "IDM"
        {extra}
        [vehicles.i1]
        class = "idm"
        train = ["wave"]
    """
    cfg = load_config(write_config(base.replace("{extra}", "accel = 1.5\ndelta = 4.0\ntau = 1.2")))
    vc = cfg.classes["idm"]
    assert isinstance(vc, NativeClass) and vc.car_follow_model == "IDM"
    assert vc.as_dict() == {"model": "sumo", "car_follow_model": "IDM", "accel": 1.5, "delta": 4.0, "tau": 1.2}
    for extra, key, words in [("speedControlGain = 0.3", "classes.idm.speedControlGain", "not a vType parameter"),
                              ("decel = -3.0", "classes.idm.decel", "must be > 0"),
                              ("tau = \"x\"", "classes.idm.tau", "must be a number")]:
        with pytest.raises(ConfigError, match=rf"exp.toml: {key}: {words}"):
            load_config(write_config(base.replace("{extra}", extra)))
    with pytest.raises(ConfigError, match=r"classes.idm.car_follow_model: must be one of ACC, CACC, IDM, Krauss"):
        load_config(write_config(base.replace('car_follow_model = "IDM"', 'car_follow_model = "Wiedemann"')
                                 .replace("{extra}", "")))
    with pytest.raises(ConfigError, match=r"classes.idm.model: must be 'linear_acc' or 'sumo'"):
        load_config(write_config(base.replace('model = "sumo"', 'model = "gipps"').replace("{extra}", "")))
    assert set(NATIVE_PARAMS) == {"ACC", "CACC", "IDM", "Krauss"}


PLATOON = """
seed = 2
test = ["wave"]
[profiles.wave]
kind = "oscillation"
speed_high = 12.0
speed_low = 4.0
decel_rate = 1.5
accel_rate = 1.5
cruise_before = 2.0
hold_low = 2.0
duration = 20.0
[profiles.brake]
kind = "decel"
speed_start = 12.0
speed_end = 6.0
rate = 2.0
start = 1.0
duration = 8.0
[classes.acc]
K = [0.3, 0.6, -0.01]
tau = 1.5
delta = 5.0
a_min = -5.0
a_max = 3.0
[classes.passive]
K = [10.0, 0.01, -0.01]
tau = 2.5
delta = 7.0
a_min = -5.0
a_max = 3.0
[classes.idm]
model = "sumo"
car_follow_model = "IDM"
tau = 1.2
[vehicles.a]
class = "acc"
train = ["brake"]
[vehicles.n]
class = "idm"
train = ["brake"]
[vehicles.p]
class = "passive"
train = ["brake"]
[vehicles.solo]
class = "acc"
train = ["brake"]
[platoons.mixed]
order = ["a", "n", "p"]
"""


def _csv(path):
    with path.open() as fh:
        rows = list(csv.reader(fh))
    values = np.array(rows[1:], dtype=float)
    return {c: values[:, j] for j, c in enumerate(rows[0])}


def test_mixed_platoon_datasets_are_against_each_predecessor(results_dir, write_config):
    cfg_path = write_config(PLATOON, "plat")
    assert main(["generate", "--jobs", "1", str(cfg_path)]) == 0
    data = results_dir / "plat" / "data"
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["platoons"] == {"mixed": ["a", "n", "p"]}
    assert manifest["classes"]["idm"] == {"model": "sumo", "car_follow_model": "IDM", "tau": 1.2}
    for scenario in ("brake", "wave"):
        cols = {v: _csv(data / f"{v}__{scenario}.csv") for v in ("a", "n", "p")}
        for ahead, me in (("a", "n"), ("n", "p")):
            np.testing.assert_array_equal(cols[me]["leader_speed"], cols[ahead]["speed"])
            np.testing.assert_array_equal(cols[me]["leader_accel"], cols[ahead]["accel"])
            np.testing.assert_array_equal(cols[me]["leader_pos"], cols[ahead]["pos"])
            np.testing.assert_allclose(cols[me]["gap"], cols[me]["leader_pos"] - 5.0 - cols[me]["pos"], atol=2e-6)
        # the first follower faces the leader itself, as a vehicle driving alone does
        np.testing.assert_array_equal(cols["a"]["leader_speed"], _csv(data / f"solo__{scenario}.csv")["leader_speed"])
        # the platoon's first follower drives as the same class alone does (only its lane position differs)
        alone = _csv(data / f"solo__{scenario}.csv")
        for c in ("speed", "accel", "gap"):
            np.testing.assert_array_equal(cols["a"][c], alone[c])
        assert not np.array_equal(cols["n"]["speed"], cols["a"]["speed"])
    cfg = load_config(cfg_path)
    assert cfg.platoons == {"mixed": ("a", "n", "p")}


def test_linear_platoon_equals_engine_platoon(results_dir, write_config):
    """A platoon of Eq. 1-2 followers gives the engine's platoon datasets, byte for byte."""
    text = PLATOON.replace('order = ["a", "n", "p"]', 'order = ["a", "p"]')
    cfg_path = write_config(text, "lin")
    assert main(["generate", "--jobs", "1", str(cfg_path)]) == 0
    cfg = load_config(cfg_path)
    from sim.datasets.generate import leader_profiles, pair_seed
    vl = leader_profiles(cfg)["wave"]
    followers = [Follower(v, LinearACC(cfg.vehicle_class(v), seed=pair_seed(cfg.seed, v, "wave"))) for v in ("a", "p")]
    traj = simulate(vl, followers, step_length=0.1, seed=1)
    for i, v in enumerate(("a", "p")):
        assert (results_dir / "lin" / "data" / f"{v}__wave.csv").read_text() == trajectory_csv(traj, i)


def test_platoon_config_errors(write_config):
    bad = PLATOON.replace('[vehicles.p]\nclass = "passive"\ntrain = ["brake"]',
                          '[vehicles.p]\nclass = "passive"\ntrain = ["wave"]')
    with pytest.raises(ConfigError, match=r"platoons.mixed.order: every vehicle of a platoon must have the same train"):
        load_config(write_config(bad))
    with pytest.raises(ConfigError, match=r"platoons.mixed.order: vehicle 'zz' is not defined"):
        load_config(write_config(PLATOON.replace('"p"]', '"zz"]')))
    two = PLATOON + '[platoons.other]\norder = ["a"]\n'
    with pytest.raises(ConfigError, match=r"platoons.other.order: vehicle 'a' is already in platoon 'mixed'"):
        load_config(write_config(two))
