"""AVs in SUMO networks (sim.traffic), through real SUMO: the ring's wave, the logged leader, cut-ins, bad [network] tables."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from badinput import REPO, check_failure, run_inprocess, run_pipeline
from numerics import assert_close
from sim.__main__ import main as sim_main
from sim.config.experiment import load_config, parse_config
from sim.traffic.run import network_variant, run_network
from federated.replay.network import within
from federated.report.results import ExperimentResults

RING = REPO / "scenarios" / "networks" / "exp5_ring.toml"
MERGE = REPO / "scenarios" / "networks" / "merge.toml"
ONRAMP = REPO / "scenarios" / "networks" / "exp6_merge.toml"


def test_all_human_ring_forms_a_stop_and_go_wave_without_collision():
    cfg = load_config(RING)
    run = run_network(cfg, network=replace(network_variant(cfg, 0, None), duration=240.0, warmup=120.0))
    m = run.metrics
    assert m.avs == 0 and m.vehicles == 22
    assert m.speed_std >= 1.0, m
    assert m.collisions == 0 and m.teleports == 0
    assert run.trace is not None and run.trace.speed.min() < 0.5  # vehicles stop in the wave
    assert m.throughput > 0 and m.fuel > 0 and m.co2 > m.fuel  # SUMO's emission model ran


def test_logged_gap_and_leader_state_equal_sumo_getleader():
    cfg = load_config(RING)
    net = replace(network_variant(cfg, 4, "acc"), duration=30.0, warmup=0.0)
    seen: dict[tuple[str, float], tuple] = {}

    def probe(api, t):
        for vid in api.vehicle.getIDList():
            if api.vehicle.getTypeID(vid) != "av":
                continue
            lid, dist = api.vehicle.getLeader(vid, 100.0)
            gap = dist + api.vehicle.getMinGap(vid)
            # the same gap from the lane positions: the ring has four 57.5 m edges and no internal lanes
            ring_pos = {v: int(api.vehicle.getRoadID(v)[1:]) * 57.5 + api.vehicle.getLanePosition(v) for v in (vid, lid)}
            by_position = (ring_pos[lid] - api.vehicle.getLength(lid) - ring_pos[vid]) % 230.0
            seen[vid, round(t, 6)] = (lid, gap, by_position, api.vehicle.getSpeed(lid), api.vehicle.getAcceleration(lid),
                                      api.vehicle.getSpeed(vid))

    run = run_network(cfg, network=net, on_step=probe)
    assert sorted(run.avs) == ["v00", "v05", "v11", "v16"]
    checked = 0
    for seg in run.segments:
        tr = seg.trajectory
        rows = [seen[seg.vehicle, round(t, 6)] for t in tr.time]
        assert {r[0] for r in rows} == {seg.leader}
        assert_close(tr.gap[:, 0], [r[1] for r in rows])
        assert_close(tr.gap[:, 0], [r[2] for r in rows], rtol=0, atol=1e-6)
        assert_close(tr.leader_speed, [r[3] for r in rows])
        assert_close(tr.leader_accel, [r[4] for r in rows])
        assert_close(tr.speed[:, 0], [r[5] for r in rows])
        checked += tr.time.size
    assert checked == 4 * round(30.0 / cfg.step_length)  # every AV step behind its one leader
    assert run.metrics.leader_changes == 0 and len(run.segments) == 4


def test_a_cut_in_changes_the_leader_and_is_counted():
    cfg = load_config(MERGE)
    run = run_network(cfg, network=replace(cfg.network, duration=40.0, warmup=0.0))
    assert run.metrics.leader_changes == len(run.leader_changes)
    cut_ins = [c for c in run.leader_changes if c.old_leader and c.new_leader and c.new_gap < c.old_gap
               and not c.new_leader.startswith("avs")]
    assert cut_ins, run.leader_changes
    c = cut_ins[0]
    mine = run.segments_of(c.vehicle)
    after = next(s for s in mine if s.leader == c.new_leader)
    before = next(s for s in mine if s.index == after.index - 1)
    assert before.leader == c.old_leader and after.start == pytest.approx(c.time)
    assert before.trajectory.time[-1] == pytest.approx(c.time - cfg.step_length)
    assert after.trajectory.gap[0, 0] == pytest.approx(c.new_gap) and before.trajectory.gap[-1, 0] == pytest.approx(c.old_gap)
    # each AV: a segment per real leader it had
    for vid in run.avs:
        into_leader = sum(1 for ch in run.leader_changes if ch.vehicle == vid and ch.new_leader)
        segs = run.segments_of(vid)
        assert len(segs) in (into_leader, into_leader + 1)
        assert [s.index for s in segs] == list(range(len(segs)))


RING_TEXT = RING.read_text()


@pytest.mark.parametrize("old, new, names", [
    ("duration = 600.0", "duration = -1.0", ["network.duration", "> 0"]),
    ("warmup = 300.0 ", "warmup = 900.0 ", ["network.warmup"]),
    ('avs = { av = "acc" }', 'avs = { av = "nope" }', ["network.avs.av", "'nope'"]),
    ('avs = { av = "acc" }', 'avs = { av = "idm" }', ["network.avs.av", "SUMO-native"]),
    ('human = "idm"', 'human = "acc"', ["network.ring.human"]),
    ("vehicles = 22", "vehicles = 22\nlanes = 2", ["network.ring.lanes", "unknown key"]),
    ("[network]\n", "[network]\nspeed = 3\n", ["network.speed", "unknown key"]),
    ("[network]\n", '[network]\nsumocfg = "x.sumocfg"\n', ["network", "exactly one"]),
    ("penetration = [0, 1, 4, 11, 22]", "penetration = [0, 23]", ["network.sweep.penetration[1]"]),
    ('classes = ["acc", "aggressive", "passive"]', 'classes = ["acc", "idm"]', ["network.sweep.classes[1]"]),
    ("seed = 5", 'seed = 5\n[profiles.c]\nkind = "cruise"\nspeed = 1.0\nduration = 2.0', ["network", "profiles"]),
])
def test_bad_network_table_is_one_error_line_and_exit_2(tmp_path, old, new, names):
    traffic_refuses(tmp_path / "ring.toml", RING_TEXT, old, new, names)


def traffic_refuses(path: Path, text: str, old: str, new: str, names: list[str]) -> None:
    """``sim traffic`` on ``text`` with ``old`` replaced by ``new`` (written to ``path``): exit 2, one
    error line naming the file and ``names``."""
    assert old in text, old
    path.write_text(text.replace(old, new, 1))
    check_failure(run_inprocess(sim_main, ["traffic", str(path)]), 2, [str(path), *names])


def test_missing_network_file_and_unknown_vtype(tmp_path):
    text = MERGE.read_text()
    path = tmp_path / "m.toml"
    path.write_text(text)  # sumocfg relative to the config: not beside the copy
    check_failure(run_inprocess(sim_main, ["traffic", str(path)]), 2, ["network.sumocfg", "file not found"])
    with pytest.raises(Exception, match=r"network\.avs\.robot: the network has no vType 'robot'"):  # read from its files
        parse_config(text.replace('avs = { av = "acc" }', 'avs = { robot = "acc" }'), name="m", base_dir=MERGE.parent)


@pytest.mark.parametrize("percent", [0, 10, 30, 55, 100])
def test_mix_switches_that_share_of_the_vehicles_spread_evenly(percent):
    from sim.traffic.spec import MixSpec

    picks = [MixSpec("human", percent).is_av(n) for n in range(200)]
    assert sum(picks) == 2 * percent  # exactly the share of every 100
    for start in range(0, 200, 10):  # and spread: every run of 10 holds the share, rounded either way
        assert abs(sum(picks[start:start + 10]) - percent / 10) < 1


def test_mix_makes_that_share_of_the_highway_avs_and_counts_every_detector_lane():
    cfg = load_config(ONRAMP)
    types: dict[str, set] = {}

    def probe(api, t):
        for vid in api.vehicle.getIDList():
            types.setdefault(vid, set()).add(api.vehicle.getTypeID(vid))

    run = run_network(cfg, network=replace(network_variant(cfg, 30, "passive"), duration=60.0, warmup=0.0), on_step=probe)
    highway = sorted((v for v in types if v.startswith("main.")), key=lambda v: int(v.split(".")[1]))
    assert all(types[v] == {"ramp_human"} for v in types if v.startswith("ramp."))  # the ramp's vType is not mixed
    avs = [v for v in highway if types[v] == {"av"}]  # switched as they depart: never seen as human
    assert set(avs) == set(run.avs) and all(types[v] in ({"av"}, {"human"}) for v in highway)
    assert len(avs) == sum(1 for n in range(len(highway)) if (n + 1) * 30 // 100 > n * 30 // 100)
    assert run.av_class == "passive" and run.penetration == 30 and run.segments
    assert run.metrics.throughput > 0  # both lanes' loops count (one lane alone carries about half)


def onramp_text() -> str:
    """exp6_merge.toml with its sumocfg path absolute (for a copy written elsewhere)."""
    return ONRAMP.read_text().replace('sumocfg = "onramp/onramp.sumocfg"',
                                      f'sumocfg = "{ONRAMP.parent / "onramp" / "onramp.sumocfg"}"')


def test_mix_all_human():
    cfg = load_config(ONRAMP)
    run = run_network(cfg, network=replace(network_variant(cfg, 0, None), duration=20.0, warmup=0.0))
    assert run.metrics.avs == 0 and run.penetration == 0 and run.av_class is None


@pytest.mark.parametrize("old, new, names", [
    ("percent = 0\n", "percent = 101\n", ["network.mix.percent", "[0, 100]"]),
    ('vtype = "human"', 'vtype = "av"', ["network.mix.vtype", "the AV vType itself"]),
    ('vtype = "human"', 'vtype = "human"\nshare = 1', ["network.mix.share", "unknown key"]),
    ("penetration = [0, 10, 30, 100]", "penetration = [0, 130]", ["network.sweep.penetration[1]"]),
    ('detector = ["down_0", "down_1"]', "detector = []", ["network.detector"]),
    ("[network.mix]\nvtype = \"human\"\npercent = 0\n", "", ["network.sweep", "[network.mix]"]),
    ('detector = ["down_0", "down_1"]', 'detector = ["down_0", "down_9"]', ["network.detector", "'down_9'"]),
    ('vtype = "human"', 'vtype = "truck"', ["network.mix.vtype", "no vType 'truck'"]),
    ('avs = { av = "acc" }', 'avs = { robot = "acc" }', ["network.avs.robot", "no vType 'robot'"]),
])
def test_bad_mix_table_is_one_error_line_and_exit_2(tmp_path, old, new, names):
    short = onramp_text().replace("duration = 480.0", "duration = 1.0").replace("warmup = 180.0", "warmup = 0.0")
    traffic_refuses(tmp_path / "onramp.toml", short, old, new, names)


def short_merge(tmp_path, duration: float = 120.0) -> Path:
    """merge.toml with its network path absolute, a shorter run and a small training schedule."""
    text = (MERGE.read_text().replace('sumocfg = "merge/merge.sumocfg"', f'sumocfg = "{MERGE.parent / "merge" / "merge.sumocfg"}"')
            .replace("duration = 240.0", f"duration = {duration}").replace("rounds = 5", "rounds = 2")
            .replace('methods = ["local", "federated", "personalized"]', 'methods = ["local", "federated"]'))
    path = tmp_path / "merge.toml"
    path.write_text(text)
    return path


def test_generate_writes_each_avs_stretches_split_in_time(tmp_path, monkeypatch):
    from sim.traffic.datasets import MIN_PIECE, network_dataset
    monkeypatch.setenv("DRIVEFED_RESULTS", str(tmp_path / "results"))
    config = short_merge(tmp_path)
    assert run_inprocess(sim_main, ["generate", str(config)]).code == 0
    data = tmp_path / "results" / "merge" / "data"
    manifest = json.loads((data / "manifest.json").read_text())
    assert len(manifest["vehicles"]) >= 5
    cfg = load_config(config)
    for vehicle, spec in manifest["vehicles"].items():
        entries = [e for e in manifest["files"].values() if e["vehicle"] == vehicle]
        train = [e for e in entries if e["role"] == "train"]
        test = [e for e in entries if e["role"] == "test"]
        assert train and test and spec["train"] == ["drive"] and spec["test"] == ["drive_test"]
        assert all(e["rows"] * cfg.step_length >= MIN_PIECE for e in entries)
        last_train = max(e["start"] + (e["rows"] - 1) * cfg.step_length for e in train)
        assert last_train < min(e["start"] for e in test)  # held out in time: no test row before a training row
    texts, again = network_dataset(cfg, run_network(cfg))  # in memory: the same files, byte for byte
    assert again == manifest
    assert {name: (data / name).read_text() for name in texts} == texts


LEARN = """
[model]
preset = "dynamic"
inputs = ["gap", "dv", "speed", "leader_accel", "accel"]
methods = ["local", "federated"]
cond_cap = 128
prior = "calibrated"
calibration_starts = 1

[federated]
rounds = 2
local_steps = 5
batch_size = 64
personalization_steps = 5
"""


def short_onramp(tmp_path) -> Path:
    """exp6_merge with 20 % AVs of class acc, 60 s, a sweep of 10 and 20 %, and a small training schedule."""
    text = (onramp_text()
            .replace("duration = 480.0", "duration = 60.0").replace("warmup = 180.0", "warmup = 20.0")
            .replace("percent = 0\n", "percent = 20\n").replace("penetration = [0, 10, 30, 100]", "penetration = [10, 20]")
            .replace('classes = ["acc", "aggressive", "passive"]', 'classes = ["acc"]'))
    path = tmp_path / "onramp.toml"
    path.write_text(text + LEARN)
    return path


def test_network_datasets_train_and_replay(tmp_path):
    """make scenarios/train/replay of a user network with a mix: each AV's law calibrated, the GPs trained,
    replayed at the trained AV share and at every share of the sweep."""
    config = short_onramp(tmp_path)
    env = {"DRIVEFED_RESULTS": str(tmp_path / "results"), "DRIVEFED_CACHE": str(tmp_path / "cache")}
    run_pipeline(config, ["sim generate", "federated train", "federated replay"], env)
    out = tmp_path / "results" / "onramp"
    metrics = json.loads((out / "metrics.json").read_text())
    cars = set(json.loads((out / "data" / "manifest.json").read_text())["vehicles"])
    assert set(metrics["calibrated"]) == cars and {"local", "federated", "calibrated"} <= set(metrics["rmse"])
    for method in ("local", "federated", "calibrated"):
        assert set(metrics["rmse"][method]) == cars
    replay = json.loads((out / "replay.json").read_text())
    assert replay["kind"] == "recorded" and set(replay["vehicles"]) == cars
    # each method's models back in the network, against the run the data came from
    net = replay["network"]
    cfg = load_config(config)
    true = run_network(cfg).metrics.as_dict()
    assert net["true"]["mean_speed"] == pytest.approx(true["mean_speed"], rel=1e-5)  # replay.json rounds
    assert net["true"]["avs"] == true["avs"] and net["true"]["collisions"] == true["collisions"]
    assert set(net["methods"]) == {"local", "federated", "calibrated"}
    for method, m in net["methods"].items():
        assert "error" not in m, (method, m)
        assert m["relative"]["mean_speed"] == pytest.approx((m["mean_speed"] - true["mean_speed"]) / true["mean_speed"],
                                                            abs=1e-4)
        assert m["within"] == within(net["true"], m)
        assert m["own_class_avs"] == true["avs"] - len(cars)  # the AVs without data keep their class
    # the sweep: the trained share is the comparison above; 10 % is the class's run at 10 % vs the dealt-out models
    assert sorted(net["penetrations"]) == ["10", "20"]
    assert net["penetrations"]["20"]["methods"] == net["methods"]
    ten = run_network(cfg, network=network_variant(cfg, 10, "acc")).metrics.as_dict()
    assert net["penetrations"]["10"]["true"]["mean_speed"] == pytest.approx(ten["mean_speed"], rel=1e-5)
    for method, m in net["penetrations"]["10"]["methods"].items():
        assert "error" not in m and m["own_class_avs"] == 0, (method, m)  # every AV got a car's model
        assert m["avs"] > 0 and m["within"] == within(net["penetrations"]["10"]["true"], m)
    report = (out / "report.md").read_text()
    assert "## Learned models back in the network" in report and "At every penetration of the sweep" in report
    assert ExperimentResults(out).from_network and "Recorded cars" not in report  # the AVs' data are no recorded cars
    row = next(line for line in report.splitlines() if line.startswith("| `local` |") and "worst" in line)
    ten_local = net["penetrations"]["10"]["methods"]["local"]
    assert row.split(" | ")[1].startswith("within (" if ten_local["within"] else "not within (")


def test_within_reads_relative_absolute_and_missing_metrics():
    base = {"mean_speed": 10.0, "speed_std": 2.0, "throughput": 1000.0, "fuel_per_km": 50.0, "co2_per_km": 150.0,
            "min_ttc": 3.0, "collisions": 0}
    assert within(base, dict(base, mean_speed=10.9, throughput=1090.0))  # 9 %
    assert not within(base, dict(base, throughput=1200.0))  # 20 %
    assert not within(base, dict(base, collisions=1))  # a collision the true run did not have
    calm = dict(base, speed_std=0.01, min_ttc=None)  # a ring whose wave died out: no follower closes in
    assert within(calm, dict(calm, speed_std=0.008))  # -20 %, but 2 mm/s
    assert not within(calm, dict(calm, min_ttc=1.0))  # a closing-in the true run never had


def test_generate_refuses_a_network_run_that_gives_no_av_data():
    check_failure(run_inprocess(sim_main, ["generate", str(RING)]), 2, ["network.avs", "no AV drove"])


def test_a_factory_per_av_drives_as_the_shared_batched_controller():
    from sim.sumo.controllers import LinearACC
    cfg = load_config(RING)
    net = replace(network_variant(cfg, 4, "aggressive"), duration=20.0, warmup=0.0)
    shared = run_network(cfg, network=net)
    own = run_network(cfg, {"av": lambda vid: LinearACC(cfg.classes["aggressive"])}, network=net)
    assert [s.vehicle for s in own.segments] == [s.vehicle for s in shared.segments]
    for a, b in zip(own.segments, shared.segments):
        assert_close(a.trajectory.speed, b.trajectory.speed, rtol=1e-9, atol=1e-9)
        assert_close(a.trajectory.gap, b.trajectory.gap, rtol=1e-9, atol=1e-9)
    # a factory handing two AVs each one of two instances: each pair commanded together, batched
    pairs, made, calls = {}, [], []

    class Counting(LinearACC):
        def command(self, state, dt):
            calls.append(state.speed.size)
            return super().command(state, dt)

    def paired(vid):
        key = sorted(own.avs).index(vid) // 2
        if key not in pairs:
            pairs[key] = Counting(cfg.classes["aggressive"])
            made.append(pairs[key])
        return pairs[key]

    two = run_network(cfg, {"av": paired}, network=net)
    assert len(made) == 2 and set(calls) == {2} and len(calls) == 2 * round(20.0 / cfg.step_length)
    for a, b in zip(two.segments, shared.segments):
        assert_close(a.trajectory.speed, b.trajectory.speed, rtol=1e-9, atol=1e-9)


def test_networks_page_python_runs(monkeypatch, capsys):
    import re
    text = (REPO / "docs" / "networks.md").read_text()
    blocks = re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)
    assert blocks
    monkeypatch.chdir(REPO)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "docs/networks.md", "exec"), namespace)
    assert "speed std" in capsys.readouterr().out


def test_traffic_sweep_writes_json_tables_and_figures_and_the_results_page_reads_them(tmp_path, monkeypatch):
    from federated.__main__ import main as federated_main

    text = (onramp_text()
            .replace("duration = 480.0", "duration = 40.0").replace("warmup = 180.0", "warmup = 10.0")
            .replace("penetration = [0, 10, 30, 100]", "penetration = [30, 0]")
            .replace('classes = ["acc", "aggressive", "passive"]', 'classes = ["passive", "acc"]'))
    path = tmp_path / "onramp.toml"
    path.write_text(text)
    root = tmp_path / "results"
    monkeypatch.setenv("DRIVEFED_RESULTS", str(root))
    assert sim_main(["traffic", "--jobs", "1", str(path)]) == 0
    record = json.loads((root / "onramp" / "traffic.json").read_text())
    runs = [(r["class"], r["penetration"]) for r in record["runs"]]
    assert runs == [(None, 0), ("passive", 30), ("acc", 30)]  # all human first, then the sweep's order
    assert record["network"]["penetration_unit"] == "percent" and record["network"]["detector"] == ["down_0", "down_1"]
    human, passive, acc = (r["metrics"] for r in record["runs"])
    assert human["avs"] == 0 and passive["avs"] > 0 and acc["avs"] > 0
    assert record["speed_std"] == {"passive": {"0": human["speed_std"], "30": passive["speed_std"]},
                                   "acc": {"0": human["speed_std"], "30": acc["speed_std"]}}
    assert (root / "onramp" / "traffic" / "penetration.png").stat().st_size > 10_000
    table = (root / "onramp" / "traffic.md").read_text()
    assert f"| passive | 30 | {passive['mean_speed']:.2f} | {passive['speed_std']:.2f} | {passive['throughput']:.0f} |" in table
    out = tmp_path / "results.md"
    assert federated_main(["docs", "--out", str(out), "--readme", str(tmp_path / "no_readme.md")]) == 0
    page = out.read_text()
    assert "## onramp: traffic" in page and f"| acc | 30 | {acc['mean_speed']:.2f} |" in page


CALIBRATED_CAR = {"K": [0.08, 0.35, 0.0], "tau": 1.1, "delta": 3.5, "a_min": -6.0, "a_max": 4.0, "actuator_lag": 0.4}


def test_a_calibrated_car_of_a_recorded_experiment_drives_the_ring(tmp_path, monkeypatch):
    """[classes.x] calibrated = "<experiment>", car = "<car>": the car's law from that experiment's metrics.json
    (the file make train writes; here written with a law of that shape), read at load time, hashed with the config."""
    results = tmp_path / "results"
    (results / "real").mkdir(parents=True)
    metrics = results / "real" / "metrics.json"
    metrics.write_text(json.dumps({"calibrated": {"CAR_X": CALIBRATED_CAR, "CAR_Y": dict(CALIBRATED_CAR, tau=2.0)}}))
    monkeypatch.setenv("DRIVEFED_RESULTS", str(results))
    ring = RING_TEXT.replace("duration = 600.0", "duration = 40.0").replace("warmup = 300.0 ", "warmup = 10.0 ")
    by_name = tmp_path / "by_name.toml"
    by_name.write_text(ring + '\n[classes.car]\ncalibrated = "real"\ncar = "CAR_X"\n')
    by_numbers = tmp_path / "by_numbers.toml"
    law = CALIBRATED_CAR
    by_numbers.write_text(ring + f'\n[classes.car]\nK = {law["K"]}\ntau = {law["tau"]}\ndelta = {law["delta"]}\n'
                          f'a_min = {law["a_min"]}\na_max = {law["a_max"]}\nactuator_lag = {law["actuator_lag"]}\n')
    named, numbered = load_config(by_name), load_config(by_numbers)
    assert named.classes["car"] == numbered.classes["car"]
    net = lambda cfg: network_variant(cfg, 4, "car")  # noqa: E731
    a = run_network(named, network=net(named), trace=False)
    b = run_network(numbered, network=net(numbered), trace=False)
    assert a.metrics == b.metrics and a.metrics.avs == 4  # the same law drives the same ring (same code path)
    sim_hash = named.sim_hash
    metrics.write_text(json.dumps({"calibrated": {"CAR_X": dict(CALIBRATED_CAR, tau=1.2)}}))
    assert load_config(by_name).sim_hash != sim_hash  # a recalibrated car is another experiment
    by_name.write_text(ring + '\n[classes.car]\ncalibrated = "real"\ncar = "CAR_Z"\n')
    check_failure(run_inprocess(sim_main, ["traffic", str(by_name)]), 2, [str(by_name), "classes.car.car", "CAR_X"])
    by_name.write_text(ring + '\n[classes.car]\ncalibrated = "untrained"\ncar = "CAR_X"\n')
    check_failure(run_inprocess(sim_main, ["traffic", str(by_name)]), 2,
                  [str(by_name), "classes.car.calibrated", "metrics.json", "train"])


def test_rows_with_the_bumpers_overlapping_are_cut_out_of_the_datasets():
    """A collision (gap <= 0; SUMO lets the vehicles overlap) is not car following: its rows are dropped and
    the stretch is cut around them, each side a piece of its own if long enough."""
    from sim.sumo.engine import Trajectory
    from sim.traffic.datasets import split_pieces
    from sim.traffic.run import Segment

    dt, n = 0.1, 400  # 40 s behind one leader
    t = np.arange(1, n + 1) * dt
    gap = np.full(n, 8.0)
    gap[100:130] = -0.5  # 3 s overlapping at 10-13 s
    gap[150] = 0.0  # touching at 15 s
    col = lambda x: x.reshape(-1, 1).copy()  # noqa: E731
    traj = Trajectory(step_length=dt, time=t, leader_speed=np.full(n, 3.0), leader_accel=np.zeros(n),
                      leader_pos=np.arange(n) * 0.3 + 13.0, follower_names=("av",), speed=col(np.full(n, 3.0)),
                      accel=col(np.zeros(n)), gap=col(gap), pos=col(np.arange(n) * 0.3))
    pieces = split_pieces([Segment("av", "lead", 0, traj)], test_fraction=0.25, step_length=dt)
    spans = {role: [(round(float(p.time[0]), 1), round(float(p.time[-1]), 1)) for _, p in got]
             for role, got in pieces.items()}
    # train: 0.1-10.0 s (100 rows), 13.1-15.0 s (20 rows < 5 s: dropped), 15.2-30.0 s; test from the split at 30.025 s
    assert spans == {"train": [(0.1, 10.0), (15.2, 30.0)], "test": [(30.1, 40.0)]}
    assert all((p.gap > 0).all() for got in pieces.values() for _, p in got)
