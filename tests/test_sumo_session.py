"""One SUMO session (sim.sumo.session) under the engine, the batched harness and the network runner, one step loop
(sim.sumo.loop) under the first two, and the one result type all three return (sim.sumo.trajectory); real SUMO
through libsumo."""
from __future__ import annotations

import ast
import dataclasses
import re

import numpy as np
import pytest

from conftest import wave
from numerics import assert_close
from test_architecture import REPO, module_files
from sim.config.experiment import VehicleClass, parse_config
from sim.sumo.batch import Member, Run, run_batch
from sim.sumo.controllers import LinearACC
from sim.sumo.engine import Follower, simulate
from sim.sumo.session import Onsets, SimulationError
from sim.sumo.trajectory import Collision, Trajectory
from sim.traffic.run import run_network
from sim.traffic.study import traffic_record

DT = 0.1
ACC = VehicleClass("acc", (0.3, 0.6, -0.01), tau=1.5, delta=5.0, a_min=-5.0, a_max=3.0)
LAGGED = VehicleClass("lagged", (0.2, 0.5, 0.1), tau=1.2, delta=4.0, a_min=-4.0, a_max=2.5, actuator_lag=0.3,
                      noise_gap=0.1, noise_speed=0.05)
WEAK = dataclasses.replace(ACC, name="weak", a_min=-0.5)
EMERGENCY_STOP = np.concatenate([np.full(10, 15.0), np.linspace(15.0, 0.0, 31), np.zeros(60)])
# SUMO's start and stop, a step, the step's event counts, its collision reports and the state reads of the check:
# the session's alone (the raw libsumo names too)
SESSION_CALLS = {"simulationStep", "simulation_step", "getCollisions", "getCollidingVehiclesNumber",
                 "simulation_getCollidingVehiclesNumber", "getStartingTeleportNumber",
                 "simulation_getStartingTeleportNumber", "getArrivedNumber", "simulation_getArrivedNumber",
                 "getLanePosition", "vehicle_getLanePosition", "vehicle_setSpeed"}
# four AVs of a class that barely brakes among the ring's IDM humans, its checks off (speed mode 32): they collide
BLIND_RING = """
seed = 5
step_length = 0.1
[network]
duration = 20.0
avs = { av = "blind" }
[network.ring]
human = "idm"
penetration = 4
[classes.idm]
model = "sumo"
car_follow_model = "IDM"
accel = 1.0
decel = 1.5
tau = 1.0
minGap = 2.0
[classes.blind]
K = [0.05, 0.05, 0.0]
tau = 0.1
delta = 0.0
a_min = -0.05
a_max = 3.0
"""


def sumo_names(path) -> set[str]:
    """The SUMO calls of :data:`SESSION_CALLS` a module names, and ``api.start``/``api.close`` (SUMO's start, stop)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Attribute):
            if node.attr in SESSION_CALLS:
                out.add(node.attr)
            elif node.attr in ("start", "close") and isinstance(node.value, ast.Name) and node.value.id == "api":
                out.add(f"api.{node.attr}")
    return out


def test_sumo_is_started_stepped_polled_checked_and_stopped_by_the_session_alone():
    names = {module: sumo_names(path) for module, path in module_files(REPO, packages=("sim",)).items()}
    assert {"api.start", "api.close", "getCollisions", "getLanePosition"} <= names["sim.sumo.session"]
    elsewhere = {module: sorted(found) for module, found in names.items() if found and module != "sim.sumo.session"}
    assert not elsewhere, f"SUMO driven outside sim.sumo.session: {elsewhere}"


def test_the_engine_and_the_batched_harness_step_one_loop_to_one_trajectory_type():
    leader = wave()
    alone = simulate(leader, [Follower("a", LinearACC(ACC, seed=7)), Follower("b", LinearACC(LAGGED, seed=8))],
                     step_length=DT)
    batched, short = run_batch([Run("pair", leader, (Member("a", ACC, 7), Member("b", LAGGED, 8))),
                                Run("short", leader[:50], (Member("c", LAGGED, 1),))], step_length=DT)
    assert type(alone) is type(batched) is type(short) is Trajectory
    assert batched.follower_names == ("a", "b") and short.speed.shape == (50, 1)
    for key in ("time", "leader_speed", "leader_accel", "leader_pos", "speed", "accel", "gap", "pos"):
        assert_close(getattr(batched, key), getattr(alone, key), err_msg=key)
    assert {"loop", "loop_cpu"} <= set(alone.timings) and {"loop", "loop_cpu"} <= set(batched.timings)


def test_a_collision_onset_is_one_type_whichever_loop_saw_it():
    recorded = simulate(EMERGENCY_STOP, [Follower("weak_av", LinearACC(WEAK))], step_length=DT, on_collision="record")
    assert recorded.collisions
    assert all(type(c) is Collision and (c.vehicle, c.leader) == ("weak_av", "leader") and c.gap < 0
               for c in recorded.collisions)
    with pytest.raises(SimulationError, match=r"collision: follower 'weak_av' ran into 'leader' at t=(\d+\.\d\d) s, "
                                              r"gap -[\d.]+ m \(run stop\)") as raised:
        run_batch([Run("stop", EMERGENCY_STOP, (Member("weak_av", WEAK),))], step_length=DT)
    assert float(re.search(r"t=([\d.]+) s", str(raised.value)).group(1)) == pytest.approx(recorded.collisions[0].time,
                                                                                          abs=0.005)

    cfg = parse_config(BLIND_RING, name="blind_ring")
    run = run_network(cfg)
    assert run.collisions and all(type(c) is Collision and c.gap is None for c in run.collisions)
    assert all(type(s.trajectory) is Trajectory for s in run.segments) and run.segments
    assert run.metrics.av_collisions == sum(c.vehicle in run.avs for c in run.collisions) > 0
    written = traffic_record(cfg, [run])["runs"][0]["collisions"]
    assert [(w["collider"], w["victim"], w["collider_is_av"]) for w in written] == \
        [(c.vehicle, c.leader, c.vehicle in run.avs) for c in run.collisions]
    # an onset is a pair newly overlapping: no pair starts twice in a row of steps
    starts = {}
    for c in run.collisions:
        pair = (c.vehicle, c.leader)
        assert starts.get(pair) is None or c.time - starts[pair] > DT + 1e-9, (pair, c.time)
        starts[pair] = c.time


def test_onsets_are_the_keys_the_step_before_did_not_report():
    onsets = Onsets()
    assert onsets.new(["a", "b"]) == ["a", "b"]
    assert onsets.new(["a", "c", "c"]) == ["c", "c"]  # a: still overlapping; c reported twice, twice new
    assert onsets.new(()) == []
    assert onsets.new(["a"]) == ["a"]  # apart one step: a new onset
