"""AVs in SUMO networks (sim.traffic), through real SUMO: the ring's wave, the logged leader, cut-ins, bad [network] tables."""
from __future__ import annotations

from dataclasses import replace

import pytest

from badinput import REPO, check_failure, run_inprocess
from numerics import assert_close
from sim.__main__ import main as sim_main
from sim.config.experiment import load_config, parse_config
from sim.traffic.run import ring_variant, run_network

RING = REPO / "scenarios" / "networks" / "exp5_ring.toml"
MERGE = REPO / "scenarios" / "networks" / "merge.toml"


def test_all_human_ring_forms_a_stop_and_go_wave_without_collision():
    cfg = load_config(RING)
    run = run_network(cfg, network=replace(ring_variant(cfg, 0, None), duration=240.0, warmup=120.0))
    m = run.metrics
    assert m.avs == 0 and m.vehicles == 22
    assert m.speed_std >= 1.0, m
    assert m.collisions == 0 and m.teleports == 0
    assert run.trace is not None and run.trace.speed.min() < 0.5  # vehicles stop in the wave
    assert m.throughput > 0 and m.fuel > 0 and m.co2 > m.fuel  # SUMO's emission model ran


def test_logged_gap_and_leader_state_equal_sumo_getleader():
    cfg = load_config(RING)
    net = replace(ring_variant(cfg, 4, "acc"), duration=30.0, warmup=0.0)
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
    assert old in RING_TEXT, old
    path = tmp_path / "ring.toml"
    path.write_text(RING_TEXT.replace(old, new, 1))
    check_failure(run_inprocess(sim_main, ["traffic", str(path)]), 2, [str(path), *names])


def test_missing_network_file_and_unknown_vtype(tmp_path):
    text = MERGE.read_text()
    path = tmp_path / "m.toml"
    path.write_text(text)  # sumocfg relative to the config: not beside the copy
    check_failure(run_inprocess(sim_main, ["traffic", str(path)]), 2, ["network.sumocfg", "file not found"])
    cfg = parse_config(text.replace('avs = { av = "acc" }', 'avs = { robot = "acc" }')
                       .replace("duration = 240.0", "duration = 1.0").replace("warmup = 30.0", "warmup = 0.0"), name="m", base_dir=MERGE.parent)
    with pytest.raises(Exception, match=r"network\.avs\.robot: the network has no vType 'robot'"):
        run_network(cfg)


def test_generate_and_train_refuse_a_network_experiment():
    check_failure(run_inprocess(sim_main, ["generate", str(RING)]), 2, ["network", "python -m sim traffic"])
    from federated.config import load_setup
    from sim.config.experiment import ConfigError
    with pytest.raises(ConfigError, match="network: an experiment on a SUMO network"):
        load_setup(RING)


def test_a_factory_per_av_drives_as_the_shared_batched_controller():
    from sim.sumo.controllers import LinearACC
    cfg = load_config(RING)
    net = replace(ring_variant(cfg, 4, "aggressive"), duration=20.0, warmup=0.0)
    shared = run_network(cfg, network=net)
    own = run_network(cfg, {"av": lambda vid: LinearACC(cfg.classes["aggressive"])}, network=net)
    assert [s.vehicle for s in own.segments] == [s.vehicle for s in shared.segments]
    for a, b in zip(own.segments, shared.segments):
        assert_close(a.trajectory.speed, b.trajectory.speed, rtol=1e-9, atol=1e-9)
        assert_close(a.trajectory.gap, b.trajectory.gap, rtol=1e-9, atol=1e-9)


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
