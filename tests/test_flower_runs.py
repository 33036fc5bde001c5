"""Real Flower runs on the smoke config (real SUMO data): equivalence, faults, deployment.

- ``make train RUNNER=flower`` (Flower's simulation engine) reproduces the in-process
  metrics, θ̂ after every round and the personalized parameters; no message carries data.
- Faults on Flower (a ClientApp that errors, times out, drops out, sends NaN or wild
  values) follow the in-process runner's rules round by round.
- Deployment (a real ``flower-superlink`` and one ``flower-supernode`` per vehicle on
  127.0.0.1): tests/test_flower_node_kill.py, with TLS tests/test_flower_tls.py.
"""
from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import federated.federation.flower.runner as flower_runner
from federated.federation.flower.federations import Simulation
from federated.federation.client import VehicleClient
from federated.federation.flower.launch import APP_DIR
from federated.federation.flower.processes import pids_with_env
from federated.config import load_setup
from federated.federation.builders import client_settings, make_strategy, make_template, vehicle_arrays
from federated.pipelines.train import train_main
from federated.data import load_experiment
from federated.federation.inprocess import DroppedOut, run_inprocess
from federated.federation.strategy import FederationError

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "scenarios" / "smoke" / "smoke.toml"
TOL = 1e-12  # absolute, on log-space parameters of order 1


@contextlib.contextmanager
def results_at(root: Path):
    old = os.environ.get("DRIVEFED_RESULTS")
    os.environ["DRIVEFED_RESULTS"] = str(root)
    try:
        yield root
    finally:
        if old is None:
            os.environ.pop("DRIVEFED_RESULTS", None)
        else:
            os.environ["DRIVEFED_RESULTS"] = old


def fleet(mean: str):
    """The pipeline's clients, template and strategy for the smoke config (in-process view)."""
    torch.set_num_threads(1)
    setup = load_setup(SMOKE)
    data = load_experiment(setup.data_dir, setup.experiment.name)
    template = make_template(setup, mean)
    settings = client_settings(setup.fed)
    clients = [VehicleClient(v, template, *vehicle_arrays(setup.features, vd), settings) for v, vd in data.vehicles.items()]
    return setup, data, clients, template, make_strategy(template, setup.fed)


def assert_params_close(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for name in a:
        np.testing.assert_allclose(b[name], a[name], rtol=0, atol=TOL, err_msg=name)


def assert_no_flower_processes_left(work: Path) -> None:
    """No live process runs with this run's FLWR_HOME (every Flower program gets it)."""
    entry = f"FLWR_HOME={work / 'flwr-home'}"
    left = pids_with_env(entry)
    details = []
    for pid in left:
        with contextlib.suppress(OSError):
            details.append(f"{pid}: {Path(f'/proc/{pid}/cmdline').read_bytes().replace(bytes(1), b' ').decode()[:200]}")
    assert not left, "processes left running:\n" + "\n".join(details)


# -- equivalence: make train RUNNER=flower ---------------------------------------------------

@contextlib.contextmanager
def flower_calls_recorded(tmp_path_factory):
    """Inside the block every ``run_flower`` call of the pipeline runs for real (its own work folder)
    and is appended to the yielded list: clients, initial, strategy, rounds, method, result, work."""
    calls: list[dict] = []
    real_run_flower = flower_runner.run_flower

    def recording_run_flower(clients, initial_params, strategy, rounds, **kwargs):
        work = tmp_path_factory.mktemp(f"flower_work_{kwargs.get('method')}")
        result = real_run_flower(clients, initial_params, strategy, rounds, work_dir=work, **kwargs)
        calls.append({"clients": clients, "initial": initial_params, "strategy": strategy, "rounds": rounds,
                      "method": kwargs.get("method"), "result": result, "work": work})
        return result

    flower_runner.run_flower = recording_run_flower
    try:
        yield calls
    finally:
        flower_runner.run_flower = real_run_flower


def train_both_runners(config: Path, roots: dict[str, Path], tmp_path_factory) -> tuple[dict, list[dict]]:
    """``make train`` of ``config`` in-process (a separate process: the Flower run mostly waits on
    Flower's processes, so the two share the cores) and on Flower in this one, into ``roots[runner]``
    (each holding ``<exp>/data``): ({runner: metrics.json text}, the recorded Flower calls)."""
    inprocess = subprocess.Popen([sys.executable, "-m", "federated", "train", str(config)], cwd=REPO,
                                 env={**os.environ, "DRIVEFED_RESULTS": str(roots["inprocess"])},
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with flower_calls_recorded(tmp_path_factory) as calls, results_at(roots["flower"]):
            assert train_main([config], runner="flower") == 0
    finally:
        _, err = inprocess.communicate(timeout=1800)  # a cap: the in-process train takes seconds idle
    assert inprocess.returncode == 0, err[-2000:]
    return {runner: (root / config.stem / "metrics.json").read_text() for runner, root in roots.items()}, calls


#: the zero-mean family on Flower here; the linear mean's shared weights travel in test_flower_recorded
#: (the same train_main path, a [recorded] experiment) and test_flower_tls. One Flower run, not two:
#: each starts its own SuperLink and Ray cluster (~30 CPU-s on 2 cores)
METHODS = '["local", "pooled", "federated", "personalized"]'


@pytest.fixture(scope="module")
def trained(smoke_data, tmp_path_factory):
    """The smoke config (its zero-mean methods, :data:`METHODS`) trained in-process and on Flower; the
    Flower calls are recorded."""
    roots = {}
    for runner in ("inprocess", "flower"):
        roots[runner] = tmp_path_factory.mktemp(f"train_{runner}")
        (roots[runner] / "smoke").mkdir()
        os.symlink(smoke_data / "smoke" / "data", roots[runner] / "smoke" / "data")
    config = tmp_path_factory.mktemp("flower_config") / SMOKE.name  # the same stem: the same data folder
    config.write_text(SMOKE.read_text() + f"\n[model]\nmethods = {METHODS}\n")
    return train_both_runners(config, roots, tmp_path_factory)


def test_train_on_flower_reproduces_the_inprocess_metrics(trained):
    metrics, calls = trained
    assert [c["method"] for c in calls] == ["federated"]  # federated ran on Flower, once
    inprocess, on_flower = json.loads(metrics["inprocess"]), json.loads(metrics["flower"])
    assert inprocess["settings"]["federated"].pop("runner") == "inprocess"
    assert on_flower["settings"]["federated"].pop("runner") == "flower"
    assert on_flower == inprocess  # every RMSE, θ̂, round record; metrics.json rounds to 6 digits


def rounds_match_inprocess(call: dict):
    """Rerun a recorded Flower call in-process: θ̂ after every round and the result equal; the reference."""
    seen = []
    reference = run_inprocess(call["clients"], call["initial"], call["strategy"], call["rounds"], progress=False,
                              on_round=lambda r, p: seen.append(p))
    result = call["result"]
    assert len(result.round_params) == len(seen) == call["rounds"]
    for ours, theirs in zip(seen, result.round_params):
        assert_params_close(ours, theirs)
    assert_params_close(reference.params, result.params)
    return reference


def test_global_params_after_every_round_match_inprocess(trained):
    _, calls = trained
    for call in calls:
        reference, result = rounds_match_inprocess(call), call["result"]
        for a, b in zip(reference.history, result.history):
            assert (a.round, a.replied, a.missing, a.rejected) == (b.round, b.replied, b.missing, b.rejected)
            assert b.global_loss == pytest.approx(a.global_loss, abs=TOL)


def test_personalization_runs_on_the_nodes_and_matches(trained):
    _, calls = trained
    for call in calls:
        result = call["result"]
        assert result.personalize_failed == {}
        assert set(result.personalized) == {c.vehicle for c in call["clients"]}
        for client in call["clients"]:
            assert_params_close(client.personalize(result.params).get_shared(), result.personalized[client.vehicle])


def test_no_message_carries_data(trained):
    _, calls = trained
    for call in calls:
        template = {k: list(np.shape(v)) for k, v in call["initial"].items()}
        sizes = {c.num_examples for c in call["clients"]}
        # θ as .npy (≤ 128-byte header + 8 bytes a value) plus a few scalars and names
        max_bytes = sum(128 + 8 * int(np.size(v)) for v in call["initial"].values()) + 256
        audit = call["result"].audit
        vehicles = {c.vehicle for c in call["clients"]}
        # every message in and out was audited: identify, every round, personalization
        assert {e["from"] for e in audit if e["phase"] == "identify"} == vehicles
        for v in vehicles:
            assert sum(e.get("from") == v for e in audit if e["phase"] == "train") == call["rounds"]
            assert sum(e.get("to") == v for e in audit if e["phase"] == "train") == call["rounds"]
        for entry in audit:
            for name, record in entry["records"].items():
                if record["kind"] == "array":
                    assert name == "params" and record["shapes"] == template  # only the shared parameters
                    assert not any(d in sizes for shape in record["shapes"].values() for d in shape)
                elif record["kind"] == "metric":
                    assert all(n == 0 for n in record["list_lengths"].values())  # scalars only
                else:
                    assert set(record["keys"]) <= {"vehicle", "fingerprint", "round-index", "phase"}
            assert entry["bytes"] <= max_bytes


# -- faults ---------------------------------------------------------------------------------

# s, Flower round deadline in the fault run: the wait for the slow vehicle, so the expected duration of
# its round, and the healthy replies' cap (< 1 s idle, seconds under load)
ROUND_DEADLINE = 10.0
INPROCESS_TIMEOUT = 5.0  # s, in-process round_timeout for the same plan
# (vehicle, round) -> what goes wrong; round 3 leaves no valid reply.
PLAN = {("a1", 0): "error", ("p1", 1): "slow", ("a1", 2): "dropout", ("a1", 3): "nan", ("p1", 3): "wild"}

FAULTY_CLIENT = '''
"""A drivefed ClientApp with faults injected by (vehicle, round) (test only)."""
import json
import time
from pathlib import Path

import numpy as np
from flwr.app import Message
from flwr.clientapp import ClientApp

from federated.federation.client import Reply
from federated.federation.flower import client_app as base
from federated.federation.flower.records import INFO, PARAMS, ROUND, params_from_record, reply_content
from federated.federation.flower.run_config import RunSpec
from federated.federation.inprocess import DroppedOut

PLAN = {plan!r}
CAP = {cap!r}  # s, the slow vehicle's wait for its round to close without it (a cap)

app = ClientApp()
app.query("identify")(base.identify)
app.train("personalize")(base.personalize)


@app.train()
def train(msg, context):
    vehicle = base.vehicle_of(context, RunSpec.from_run_config(context.run_config))
    round_index = int(msg.content[INFO][ROUND])
    fault = PLAN.get((vehicle, round_index))
    if fault == "error":
        raise RuntimeError(f"sensor failure on {{vehicle}}")
    if fault == "dropout":
        raise DroppedOut("link lost")
    if fault == "slow":  # reply once the round has closed without this reply (the ServerApp's progress file)
        progress = Path(RunSpec.from_run_config(context.run_config).progress)
        give_up = time.monotonic() + CAP
        while time.monotonic() < give_up:
            try:
                if json.loads(progress.read_text())["round"] > round_index:
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.1)
    reply = base.node_client(context).fit(params_from_record(msg.content[PARAMS]), round_index)
    if fault in ("nan", "wild"):
        value = np.nan if fault == "nan" else 1e6
        reply = Reply(reply.vehicle, {{k: np.full_like(v, value) for k, v in reply.params.items()}},
                      reply.num_examples, reply.metrics)
    return Message(reply_content(reply), reply_to=msg)
'''


class FaultyClient:
    """The same plan in-process, around a real VehicleClient."""

    def __init__(self, client: VehicleClient):
        self.client = client
        self.vehicle = client.vehicle

    def fit(self, global_params, round_index):
        fault = PLAN.get((self.vehicle, round_index))
        if fault == "error":
            raise RuntimeError(f"sensor failure on {self.vehicle}")
        if fault == "dropout":
            raise DroppedOut("link lost")
        if fault == "slow":
            time.sleep(INPROCESS_TIMEOUT * 1.25)
        reply = self.client.fit(global_params, round_index)
        if fault in ("nan", "wild"):
            value = np.nan if fault == "nan" else 1e6
            reply = type(reply)(reply.vehicle, {k: np.full_like(v, value) for k, v in reply.params.items()},
                                reply.num_examples, reply.metrics)
        return reply


@pytest.fixture(scope="module")
def faulty_app(tmp_path_factory) -> Path:
    """A Flower App whose ClientApp misbehaves by PLAN; the ServerApp is drivefed's."""
    app = tmp_path_factory.mktemp("faulty_app")
    manifest = (APP_DIR / "pyproject.toml").read_text()
    manifest = manifest.replace('name = "drivefed-flower"', 'name = "drivefed-faults"')
    manifest = manifest.replace('clientapp = "federated.federation.flower.client_app:app"', 'clientapp = "faulty_client:app"')
    (app / "pyproject.toml").write_text(manifest)
    (app / "faulty_client.py").write_text(textwrap.dedent(FAULTY_CLIENT.format(plan=PLAN, cap=ROUND_DEADLINE * 30)))
    return app


def test_faults_on_flower_follow_the_inprocess_rules(smoke_data, faulty_app, tmp_path):
    with results_at(smoke_data):
        setup, _, clients, template, strategy = fleet("zero")
        seen = []
        with pytest.raises(FederationError) as inproc_error:
            run_inprocess([FaultyClient(c) for c in clients], template.get_shared(), strategy, 4,
                          round_timeout=INPROCESS_TIMEOUT, progress=False, on_round=lambda r, p: seen.append(p))
        work = tmp_path / "work"
        # Two Ray workers (client_cpus=1): the slow vehicle blocks one, not the other's reply.
        with pytest.raises(FederationError) as flower_error:
            flower_runner.run_flower(clients, template.get_shared(), strategy, 4, round_timeout=ROUND_DEADLINE,
                                  progress=False, setup=setup, method="federated", app_dir=faulty_app, work_dir=work,
                                  federation=Simulation(client_cpus=1), personalize=False)
    assert_no_flower_processes_left(work)
    for error in (inproc_error.value, flower_error.value):
        message = str(error)
        assert "round 3: 0 valid replies of 2 vehicles, fewer than min_replies = 1" in message
        assert "a1 rejected (parameter" in message and "non-finite" in message
        assert "p1 rejected (parameter" in message and "out of range" in message
    record = json.loads((work / "result.json").read_text())
    rounds = record["rounds"]
    assert len(rounds) == 3 and len(seen) == 3  # rounds 0-2 aggregated what they got
    expected = [(["p1"], {"a1"}, set()), (["a1"], {"p1"}, set()), (["p1"], {"a1"}, set())]
    for r, (replied, missing, rejected) in zip(rounds, expected):
        assert (r["replied"], set(r["missing"]), set(r["rejected"])) == (replied, missing, rejected)
    assert "sensor failure on a1" in rounds[0]["missing"]["a1"]
    assert "no reply before the round deadline" in rounds[1]["missing"]["p1"]
    assert "link lost" in rounds[2]["missing"]["a1"]
    for ours, theirs in zip(seen, record["round_params"]):
        assert_params_close(ours, {k: np.asarray(v) for k, v in theirs.items()})
    log = (work / "logs" / "run.log").read_text()
    assert "round 0: vehicle a1 missing" in log and "round 3: reply of vehicle p1 rejected" in log


def node_folders(smoke_data: Path, vehicles, root: Path) -> dict[str, dict[str, str]]:
    """vehicle → its node's ``results-dir``: a folder under ``root`` holding only that vehicle's datasets
    (and the manifest), as on its own machine."""
    source, out = smoke_data / "smoke" / "data", {}
    for vehicle in vehicles:
        folder = root / f"node_{vehicle}"
        target = folder / "smoke" / "data"
        target.mkdir(parents=True)
        (target / "manifest.json").write_bytes((source / "manifest.json").read_bytes())
        for csv in source.glob(f"{vehicle}__*.csv"):
            (target / csv.name).write_bytes(csv.read_bytes())
        out[vehicle] = {"results-dir": str(folder)}
    return out
