"""A real Flower deployment, one SuperNode per vehicle, one of them killed mid-run (SIGKILL).

Real processes on 127.0.0.1 (:class:`LocalDeployment`: a SuperLink and one SuperNode per
vehicle of the smoke config), insecure (TLS and authentication: tests/test_flower_tls.py).
Every SuperNode reads its own results folder, which holds only its vehicle's datasets, and
the coordinator's is empty. Round 0 runs on both nodes and equals the in-process round.
Once the ServerApp reports round 0 done, one SuperNode is killed with SIGKILL;
``min_replies = 1`` lets the survivor carry on, so every later round aggregates it alone
and names the killed vehicle as missing, the survivor personalizes on its node and the dead
one is reported as failed. The round deadline is a generous cap: what ends the rounds after
the kill is the SuperLink declaring the dead node unavailable once its heartbeats stop
(Flower: 2 × 30 s), not the deadline. The run returns a result and no process is left running.
"""
from __future__ import annotations

import json
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import federated.federation.flower.runner as flower_runner
from federated.config import load_setup
from federated.data import load_experiment
from federated.federation.builders import client_settings, make_strategy, make_template, vehicle_arrays
from federated.federation.client import VehicleClient
from federated.federation.flower.federations import LocalDeployment
from federated.federation.flower.processes import pids_with_env
from federated.federation.inprocess import run_round
from test_flower_runs import node_folders

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "scenarios" / "smoke" / "smoke.toml"
ROUNDS = 2  # round 0 with both nodes, round 1 after the kill: the survivor alone, the dead node until it is unavailable
ROUND_TIMEOUT = 600.0  # s, a cap on a round's wait for replies (the live node's: seconds idle, more under load)
UNAVAILABLE = "Node Unavailable"  # the SuperLink's error reply for a node whose heartbeats stopped


@dataclass(frozen=True)
class KillOneNode:
    """LocalDeployment whose SuperNode ``victim`` is SIGKILLed once ``progress`` shows round ≥ ``after``."""

    victim: str
    progress: Path
    after: int
    killed: list
    inner: LocalDeployment = LocalDeployment()

    def start(self, procs, home, vehicles):
        connection = self.inner.start(procs, home, vehicles)
        node = next(p for p in procs.procs if p.name == f"supernode-{self.victim}")

        def watch():
            deadline = time.monotonic() + 3 * ROUND_TIMEOUT  # a cap: round 1 begins within seconds idle
            while time.monotonic() < deadline and node.popen.poll() is None:
                try:
                    state = json.loads(self.progress.read_text())
                except (OSError, ValueError):
                    state = None
                if state and state["round"] >= self.after:
                    os.kill(node.popen.pid, signal.SIGKILL)
                    self.killed.append((state["round"], node.popen.pid))
                    return
                time.sleep(0.05)

        threading.Thread(target=watch, daemon=True).start()
        return connection


def test_killed_supernode_leaves_the_round_to_the_others(smoke_data, tmp_path, monkeypatch):
    monkeypatch.setenv("DRIVEFED_RESULTS", str(smoke_data))
    torch.set_num_threads(1)
    setup = load_setup(SMOKE)
    data = load_experiment(setup.data_dir, setup.experiment.name)
    template = make_template(setup, "zero")
    clients = [VehicleClient(v, template, *vehicle_arrays(setup.features, vd), client_settings(setup.fed))
               for v, vd in data.vehicles.items()]
    strategy = make_strategy(template, setup.fed)
    assert strategy.min_replies == 1 and len(clients) == 2
    victim, survivor = clients[0], clients[1]
    first, _ = run_round(clients, template.get_shared(), strategy, 0)  # round 0 in-process, both vehicles
    own = node_folders(smoke_data, [c.vehicle for c in clients], tmp_path)
    work = tmp_path / "work"
    killed: list = []
    federation = KillOneNode(victim.vehicle, work / "progress.json", after=1, killed=killed,
                             inner=LocalDeployment(per_vehicle=own))
    monkeypatch.setenv("DRIVEFED_RESULTS", str(tmp_path / "coordinator"))  # empty: a node that looked there would fail
    result = flower_runner.run_flower(clients, template.get_shared(), strategy, ROUNDS, round_timeout=ROUND_TIMEOUT,
                                      progress=False, setup=setup, method="federated", federation=federation,
                                      work_dir=work, connect_timeout=ROUND_TIMEOUT)
    assert killed, "the SuperNode was never killed"
    assert not Path(f"/proc/{killed[0][1]}").exists()  # the killed node was reaped
    assert len(set(result.fleet.values())) == len(clients)  # one node per vehicle
    run_log = (work / "logs" / "run.log").read_text()
    assert "Start `flwr-serverapp` process" in run_log and "Simulation" not in run_log  # deployment runtime
    history = result.history
    assert len(history) == ROUNDS  # every round completed
    assert sorted(history[0].replied) == sorted(c.vehicle for c in clients)
    for name, value in first.items():  # round 0 on the nodes, each reading only its own data
        np.testing.assert_allclose(result.round_params[0][name], value, rtol=0, atol=1e-12, err_msg=name)
    last = history[-1]
    assert last.replied == [survivor.vehicle] and UNAVAILABLE in last.missing[victim.vehicle]
    # the rounds after the kill aggregated the survivor alone: θ̂ of the last round = its reply
    params = result.round_params[-2]
    expected, _ = run_round([survivor], params, strategy, ROUNDS - 1)
    for name, value in expected.items():
        np.testing.assert_allclose(result.params[name], value, rtol=0, atol=1e-12, err_msg=name)
    # personalization: the survivor on its node (Eq. 8 from the run's θ̂), the dead node failed
    node_log = (work / "logs" / f"supernode-{survivor.vehicle}.log").read_text()
    assert "Receiving: train message" in node_log and "Receiving: train.personalize message" in node_log
    assert set(result.personalized) == {survivor.vehicle}
    assert list(result.personalize_failed) == [victim.vehicle] and UNAVAILABLE in result.personalize_failed[victim.vehicle]
    for name, value in survivor.personalize(result.params).get_shared().items():
        np.testing.assert_allclose(result.personalized[survivor.vehicle][name], value, rtol=0, atol=1e-12,
                                   err_msg=name)
    left = pids_with_env(f"FLWR_HOME={work / 'flwr-home'}")
    assert not left, f"processes left running: {left}"
