"""Bad network experiments through ``python -m sim traffic``: one ``error:`` line naming the file and the key,
exit 2, and no results written. A user network's files are read before SUMO starts (sim.traffic.files); what
only SUMO can judge (an unknown edge or emission class, a broken net) is SUMO's own line, still exit 2.
Real SUMO (libsumo) on a copy of scenarios/networks/merge, one second simulated."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from badinput import REPO, check_failure, run_cli, run_inprocess
from sim.__main__ import main as sim_main
from sim.config.experiment import load_config

MERGE = REPO / "scenarios" / "networks" / "merge"
RING = REPO / "scenarios" / "networks" / "exp5_ring.toml"
CONFIG = """seed = 6
step_length = 0.1

[network]
sumocfg = "merge/merge.sumocfg"
avs = { av = "acc" }
duration = 1.0
warmup = 0.0
detector = "exit"

[classes.acc]
K = [0.3, 0.6, -0.01]
tau = 1.5
delta = 5.0
a_min = -5.0
a_max = 3.0
"""
AV_VTYPE = '<vType id="av" length="5" minGap="2.5"'


@pytest.fixture
def network(tmp_path, monkeypatch):
    """(config path, the merge folder's copy beside it); results go to tmp_path/results."""
    shutil.copytree(MERGE, tmp_path / "merge")
    path = tmp_path / "merge.toml"
    path.write_text(CONFIG)
    monkeypatch.setenv("DRIVEFED_RESULTS", str(tmp_path / "results"))
    return path, tmp_path / "merge"


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new))


def refused(config: Path, names: list, argv: tuple[str, ...] = ("traffic",)) -> None:
    """``python -m sim traffic CONFIG`` (in this process): exit 2, one error line naming ``names``, nothing written."""
    check_failure(run_inprocess(sim_main, [*argv, str(config)]), 2, [str(config), *names])
    assert not (config.parent / "results").exists() or not list((config.parent / "results").rglob("traffic*"))


# (id, file of the merge network, old text, new text, what the error names besides the config and the file)
FILE_CASES = [
    ("tau_zero", "merge.rou.xml", AV_VTYPE, AV_VTYPE + ' tau="0"', ["network.sumocfg", "vType 'av' tau", "> 0"]),
    ("decel_negative", "merge.rou.xml", AV_VTYPE, AV_VTYPE + ' decel="-2"', ["vType 'av' decel", "> 0"]),
    ("min_gap_negative", "merge.rou.xml", 'minGap="2.5" maxSpeed="15" speedFactor', 'minGap="-1" maxSpeed="15" speedFactor',
     ["vType 'av' minGap", ">= 0"]),
    ("accel_zero", "merge.rou.xml", AV_VTYPE, AV_VTYPE + ' accel="0"', ["vType 'av' accel", "> 0"]),
    ("human_tau_zero", "merge.rou.xml", '<vType id="human" ', '<vType id="human" tau="0" ', ["vType 'human' tau"]),
    ("length_inf", "merge.rou.xml", '<vType id="av" length="5"', '<vType id="av" length="inf"',
     ["vType 'av' length", "finite"]),
    ("length_text", "merge.rou.xml", '<vType id="av" length="5"', '<vType id="av" length="long"',
     ["vType 'av' length", "a number", "'long'"]),
    ("routes_malformed", "merge.rou.xml", "</routes>", "</route>", ["network.sumocfg", "not well-formed XML", "line"]),
    ("sumocfg_malformed", "merge.sumocfg", "</configuration>", "", ["network.sumocfg", "merge.sumocfg",
                                                                     "not well-formed XML"]),
    ("net_file_missing", "merge.sumocfg", 'value="merge.net.xml"', 'value="gone.net.xml"',
     ["network.sumocfg", "net-file 'gone.net.xml'", "file not found"]),
    ("route_file_missing", "merge.sumocfg", 'value="merge.rou.xml"', 'value="gone.rou.xml"',
     ["network.sumocfg", "route-files 'gone.rou.xml'", "file not found"]),
    ("av_vtype_unused", "merge.rou.xml", 'id="avs" type="av"', 'id="avs" type="human"',
     ["network.avs.av", "uses vType 'av'", "class 'acc' would never drive"]),
    # SUMO's own refusals, after it started: its line, still bad input
    ("unknown_edge", "merge.rou.xml", 'edges="in out"', 'edges="in nowhere"',
     ["network.sumocfg", "SUMO refused the network", "edge 'nowhere'"]),
    ("unknown_emission_class", "merge.rou.xml", 'id="av" length="5" minGap="2.5" maxSpeed="15" speedFactor="1" '
     'speedDev="0" emissionClass="HBEFA3/PC_G_EU4"', 'id="av" length="5" minGap="2.5" maxSpeed="15" speedFactor="1" '
     'speedDev="0" emissionClass="HBEFA3/NOPE"', ["network.sumocfg", "SUMO refused the network", "HBEFA3/NOPE"]),
]


@pytest.mark.parametrize("case, name, old, new, names", FILE_CASES, ids=[c[0] for c in FILE_CASES])
def test_a_bad_network_file_is_one_error_line_naming_it_and_exit_2(network, case, name, old, new, names):
    config, folder = network
    edit(folder / name, old, new)
    shown = [] if case in ("unknown_edge", "unknown_emission_class", "av_vtype_unused") else [folder / name]  # no one file
    refused(config, [*shown, *names])


def test_a_broken_net_file_is_sumos_own_line_naming_it(network):
    """Before: "SUMO failed to start ... Process Error", exit 1, SUMO's lines (naming the file) above it."""
    config, folder = network
    (folder / "merge.net.xml").write_text('<net version="1.20">\n<edge id="in">\n</net>\n')
    done = run_cli(["-m", "sim", "traffic", config], env={"DRIVEFED_RESULTS": str(config.parent / "results")})
    check_failure(done, 2, [str(config), "network.sumocfg", "SUMO refused the network", str(folder / "merge.net.xml"),
                            "Attribute 'to' is missing"])


def test_an_av_vtype_driven_through_a_distribution_is_used(network):
    config, folder = network
    edit(folder / "merge.rou.xml", '<route id="through"', '<vTypeDistribution id="mixed" vTypes="human av"/>\n'
         '    <route id="through"')
    edit(folder / "merge.rou.xml", 'id="avs" type="av"', 'id="avs" type="mixed"')
    assert load_config(config).network.av_classes == {"av": "acc"}
    edit(folder / "merge.rou.xml", 'vTypes="human av"', 'vTypes="human"')
    refused(config, ["network.avs.av", "would never drive"])


def test_a_mix_of_a_vtype_no_vehicle_drives_is_refused(network):
    config, folder = network
    edit(config, 'detector = "exit"', 'detector = "exit"\n\n[network.mix]\nvtype = "human"\npercent = 10')
    edit(folder / "merge.rou.xml", 'type="human"', 'type="av"')
    refused(config, ["network.mix.vtype", "uses vType 'human'", "no vehicle would become an AV"])


def test_an_unknown_emission_class_is_refused_not_a_traceback(network):
    """Before: libsumo's FatalTraCIError escaped as a traceback (a user network) or SUMO's text, exit 1 (the ring)."""
    config, _ = network
    edit(config, 'detector = "exit"', 'detector = "exit"\nemission_class = "HBEFA3/NOPE"')
    done = run_cli(["-m", "sim", "traffic", config], env={"DRIVEFED_RESULTS": str(config.parent / "results")})
    check_failure(done, 2, [str(config), "network.emission_class", "'HBEFA3/NOPE'"])
    ring = config.parent / "ring.toml"
    ring.write_text(RING.read_text().replace("duration = 600.0", "duration = 1.0").replace("warmup = 300.0 ", "warmup = 0.0 ")
                    .replace("[network.ring]", 'emission_class = "HBEFA3/NOPE"\n\n[network.ring]'))
    refused(ring, ["network.emission_class", "HBEFA3/NOPE"])


@pytest.mark.parametrize("old, new, names", [
    ("duration = 1.0", "duration = 0.05", ["network.duration", "less than one step of 0.1 s"]),
    ("duration = 1.0", "duration = 1e9", ["network.duration", "~1e+10 steps", "limit of 1000000 steps per run",
                                          "27.8 h at 0.1 s"]),
    ("duration = 1.0\nwarmup = 0.0", "duration = 0.1\nwarmup = 0.06", ["network.warmup", "no step of 0.1 s after it"]),
])
def test_a_duration_is_at_least_a_step_and_at_most_a_runs_limit(network, old, new, names):
    config, _ = network
    edit(config, old, new)
    done = run_cli(["-m", "sim", "traffic", config], env={"DRIVEFED_RESULTS": str(config.parent / "results")},
                   timeout=60)
    check_failure(done, 2, [str(config), *names])


CALIBRATED = {"K": [0.08, 0.35, 0.0], "tau": 1.1, "delta": 3.5, "a_min": -6.0, "a_max": 4.0, "actuator_lag": 0.4}


@pytest.mark.parametrize("law, key", [({"K": [0.08, 0.35]}, "K"), ({"tau": 0.0}, "tau"), ({"a_min": 2.0}, "a_min"),
                                      ({"actuator_lag": -1.0}, "actuator_lag"), ({"a_max": 0.0}, "a_max")])
def test_a_calibrated_class_with_a_bad_law_is_refused_at_load(network, law, key):
    """A network class ``calibrated = "<experiment>"`` reads its law from that experiment's metrics.json: checked as a
    [classes] entry is, naming the metrics file and ``calibrated.<car>.<key>`` (before: IndexError, SUMO's text or
    collisions)."""
    config, _ = network
    metrics = config.parent / "results" / "real" / "metrics.json"
    metrics.parent.mkdir(parents=True)
    metrics.write_text(json.dumps({"calibrated": {"CAR_X": {**CALIBRATED, **law}}}))
    edit(config, 'avs = { av = "acc" }', 'avs = { av = "car" }')
    config.write_text(config.read_text() + '\n[classes.car]\ncalibrated = "real"\ncar = "CAR_X"\n')
    refused(config, ["classes.car.calibrated", str(metrics), f"calibrated.CAR_X.{key}"])
