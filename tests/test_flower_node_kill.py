"""A real Flower SuperNode killed mid-run (SIGKILL): the round completes with the others.

Real processes on 127.0.0.1 (:class:`LocalDeployment`: a SuperLink and one SuperNode per
vehicle of the smoke config). Once the ServerApp reports round 0 done, one SuperNode is
killed with SIGKILL; ``min_replies = 1`` allows the rest to carry on, so every later
round aggregates the survivor alone, names the killed vehicle as missing, and the run
returns a result. No process is left running.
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

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "scenarios" / "smoke" / "smoke.toml"
ROUNDS = 2  # round 0 with both nodes, round 1 after the kill: the survivor alone, the dead node waited for
ROUND_TIMEOUT = 25.0  # s a round waits for replies: the dead node's wait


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
            deadline = time.monotonic() + 300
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
    work = tmp_path / "work"
    killed: list = []
    federation = KillOneNode(victim.vehicle, work / "progress.json", after=1, killed=killed)
    result = flower_runner.run_flower(clients, template.get_shared(), strategy, ROUNDS, round_timeout=ROUND_TIMEOUT,
                                      progress=False, setup=setup, mean="zero", federation=federation,
                                      personalize=False, work_dir=work, connect_timeout=90)
    assert killed, "the SuperNode was never killed"
    assert not Path(f"/proc/{killed[0][1]}").exists()  # the killed node was reaped
    history = result.history
    assert len(history) == ROUNDS  # every round completed
    assert sorted(history[0].replied) == sorted(c.vehicle for c in clients)
    last = history[-1]
    assert last.replied == [survivor.vehicle] and victim.vehicle in last.missing
    # the rounds after the kill aggregated the survivor alone: θ̂ of the last round = its reply
    params = result.round_params[-2]
    expected, _ = run_round([survivor], params, strategy, ROUNDS - 1)
    for name, value in expected.items():
        np.testing.assert_allclose(result.params[name], value, rtol=0, atol=1e-12, err_msg=name)
    left = pids_with_env(f"FLWR_HOME={work / 'flwr-home'}")
    assert not left, f"processes left running: {left}"
