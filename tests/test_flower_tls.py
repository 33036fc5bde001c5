"""TLS and SuperNode authentication with real Flower processes on 127.0.0.1 (smoke config).

One authenticated TLS deployment (``SecureLocalDeployment``: ``--enable-supernode-auth``,
keys registered with ``flwr supernode register``) of the smoke fleet registers a1's key only.
Before the run is submitted, p1, a fleet member never enrolled, dials in with its own key and
own data and is refused; so are intruder SuperNodes, all claiming to be vehicle a1: one with an
unregistered key, one with no key (self-registration, which only ``--enable-supernode-auth``
refuses: without the flag it joins), two without TLS, one trusting another CA. With
``min_vehicles = 1`` the run (a round and personalization) goes on with a1 alone and must equal
the in-process runner on a1. A second SuperLink with an expired certificate is refused by a
SuperNode and by the ``flwr`` CLI. Certificates are made in the test. (Two nodes aggregated on
a deployment: tests/test_flower_node_kill.py.)
"""
from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization

import federated.federation.flower.runner as flower_runner
from federated.config import load_setup
from federated.federation.flower import tls
from federated.federation.flower.deploy import SecureLocalDeployment, register_supernode
from federated.federation.flower.federations import with_free_ports
from federated.federation.flower.launch import (READY_TIMEOUT, FlowerError, flower_environment, start_superlink, start_supernode,
                                                write_connection)
from federated.federation.flower.processes import ProcessSet, free_ports, pids_with_env
from federated.federation.inprocess import run_inprocess
from federated.pipelines.methods import method_models
from test_flower_cli import _cli
from test_flower_runs import (
    SMOKE, assert_no_flower_processes_left, assert_params_close, fleet, node_folders, results_at)

REFUSED_WITHIN = READY_TIMEOUT  # s, a cap for a refused SuperNode to give up and exit (seconds idle)
ROUND_TIMEOUT = 600.0  # s, a cap: no reply is waited for in vain here (p1 never joins the run)


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> tls.CertFolder:
    """CA, server certificate for 127.0.0.1/localhost, keys for a1, p1 and an intruder."""
    return tls.generate(tmp_path_factory.mktemp("certs"), ["a1", "p1", "intruder"])


@pytest.fixture(scope="module")
def wrong_ca(tmp_path_factory) -> Path:
    """The certificate of a second CA, which did not sign the SuperLink's certificate."""
    _, cert = tls.certificate_authority("another CA")
    return tls.write_cert_pem(tmp_path_factory.mktemp("wrong_ca") / "ca.crt", cert)


class WithIntruders:
    """A :class:`SecureLocalDeployment` of the fleet but ``unenrolled`` (their keys are never
    registered; their SuperNodes, own key and own data, dial in), plus ``intruders``: SuperNodes
    claiming to be a1. All dial the SuperLink before the run is submitted and must have exited
    (refused) by then."""

    def __init__(self, certs: tls.CertFolder, per_vehicle: dict, unenrolled: list[str], intruders: dict[str, dict]):
        self.certs, self.per_vehicle, self.unenrolled, self.intruders = certs, per_vehicle, unenrolled, intruders
        self.exit_codes: dict[str, int] = {}

    def start(self, procs, home, vehicles):
        enrolled = [v for v in vehicles if v not in self.unenrolled]
        connection = SecureLocalDeployment(self.certs, per_vehicle=self.per_vehicle).start(procs, home, enrolled)

        def dial(name, **options):  # a node on a port of its own (another taken meanwhile: retried)
            return with_free_ports(procs, 1, lambda ports: start_supernode(
                procs, name=name, superlink=connection.address, port=ports[0], max_retries=0, **options))

        started = {vehicle: dial(f"supernode-{vehicle}", node_config={**self.per_vehicle[vehicle], "vehicle": vehicle},
                                 root_certificates=self.certs.ca_cert,
                                 auth_private_key=self.certs.node_private_key(vehicle))
                   for vehicle in self.unenrolled}
        started |= {name: dial(name, node_config={"vehicle": "a1"}, **options) for name, options in self.intruders.items()}
        for name, proc in started.items():
            self.exit_codes[name] = proc.popen.wait(timeout=REFUSED_WITHIN)
        return connection


# s: the run waits this long for p1, which never comes; a1 has connected before the run is submitted
# (the deployment waits for its SuperNode ID), and its identification is bounded by the round timeout
QUORUM_CONNECT_TIMEOUT = 25.0


@pytest.fixture(scope="module")
def secure_run(smoke_data, certs, wrong_ca, tmp_path_factory):
    """The authenticated TLS run of the smoke fleet with p1 never enrolled (1 round + personalization),
    and the in-process reference on a1 alone."""
    work = tmp_path_factory.mktemp("tls_work")
    with results_at(smoke_data):
        setup, _, clients, template, strategy = fleet("linear")
        a1 = next(c for c in clients if c.vehicle == "a1")
        seen = []
        reference = run_inprocess([a1], template.get_shared(), strategy, 1, progress=False,
                                  on_round=lambda r, p: seen.append(p))
        own = node_folders(smoke_data, [c.vehicle for c in clients], work.parent / "tls_nodes")
    federation = WithIntruders(certs, own, ["p1"], {
        "unregistered": {"root_certificates": certs.ca_cert, "auth_private_key": certs.node_private_key("intruder")},
        "self-registering": {"root_certificates": certs.ca_cert},  # no key: asks the Fleet API to register it
        "insecure": {},  # plain HTTP and no key: Flower would self-register it if the link allowed
        "insecure-with-key": {"auth_private_key": certs.node_private_key("a1")},
        "wrong-ca": {"root_certificates": wrong_ca, "auth_private_key": certs.node_private_key("a1")},
    })
    with results_at(work.parent / "tls_coordinator"):
        result = flower_runner.run_flower(clients, template.get_shared(), strategy, 1, round_timeout=ROUND_TIMEOUT, progress=False,
                                          setup=setup, method="federated_mean", federation=federation, work_dir=work,
                                          connect_timeout=QUORUM_CONNECT_TIMEOUT, min_vehicles=1)
    return {"clients": clients, "seen": seen, "reference": reference, "result": result, "work": work,
            "exit_codes": federation.exit_codes}


def _log(work: Path, name: str) -> str:
    return (work / "logs" / f"{name}.log").read_text()


@pytest.mark.slow
def test_authenticated_tls_federation_matches_inprocess(secure_run):
    work, result = secure_run["work"], secure_run["result"]
    assert_no_flower_processes_left(work)
    superlink = _log(work, "superlink")
    assert "Uvicorn running on https://127.0.0.1:" in superlink  # TLS on the one port
    assert "SuperNode authentication is disabled" not in superlink
    registered = dict(line.split() for line in _log(work, "registered").splitlines())
    # the fleet is exactly the registered nodes, one per vehicle
    assert {v: str(n) for v, n in result.fleet.items()} == registered
    assert list(registered) == ["a1"]
    assert f"SuperNode ID: {registered['a1']}" in _log(work, "supernode-a1")
    # θ̂ is a1's own round, as in-process with a1 alone; a1 personalized on its node
    assert_params_close(secure_run["seen"][0], result.round_params[0])
    assert_params_close(secure_run["reference"].params, result.params)
    a1 = next(c for c in secure_run["clients"] if c.vehicle == "a1")
    assert set(result.personalized) == {"a1"} and result.personalize_failed == {}
    assert_params_close(a1.personalize(result.params).get_shared(), result.personalized["a1"])


@pytest.mark.slow
def test_a_supernode_with_an_unregistered_key_is_refused(secure_run):
    """It claims to be a1; had it got in, a1 would have identified twice and the run failed."""
    work = secure_run["work"]
    assert secure_run["exit_codes"]["unregistered"] != 0
    log = _log(work, "unregistered")
    assert "Failed to initialize the connection to the SuperLink" in log
    assert "[code: 2004] Failed to activate SuperNode" in log
    assert "No SuperNode found with the given public key" in _log(work, "superlink")
    assert "SuperNode ID:" not in log
    assert [r.replied for r in secure_run["result"].history] == [["a1"]]  # the round went on without it


@pytest.mark.slow
def test_a_supernode_registering_itself_is_refused(secure_run):
    """Without --enable-supernode-auth Flower lets a keyless node register itself and join."""
    assert secure_run["exit_codes"]["self-registering"] != 0
    log = _log(secure_run["work"], "self-registering")
    assert "Failed to initialize the connection to the SuperLink" in log
    assert "[code: 2001] SuperNode authentication is enabled. All SuperNodes must be registered via the CLI" in log
    assert "SuperNode ID:" not in log


@pytest.mark.slow
def test_a_supernode_without_tls_is_refused(secure_run):
    work = secure_run["work"]
    assert secure_run["exit_codes"]["insecure"] != 0
    log = _log(work, "insecure")
    assert "Starting insecure channel" in log  # it really tried plain HTTP
    assert "Failed to initialize the connection to the SuperLink" in log
    # the TLS port, not an API error: it hangs up on plain HTTP (closed, or reset when it is busy)
    assert "Server disconnected without sending a response" in log or "Connection reset by peer" in log
    assert "[code:" not in log and "SuperNode ID:" not in log


@pytest.mark.slow
def test_a_supernode_with_a_key_but_without_tls_refuses_to_start(secure_run):
    """Flower's SuperNode itself will not send an authenticated identity over plain HTTP."""
    assert secure_run["exit_codes"]["insecure-with-key"] != 0
    log = _log(secure_run["work"], "insecure-with-key")
    assert "Exit Code: 303" in log  # SUPERNODE_STARTED_WITHOUT_TLS_BUT_NODE_AUTH_ENABLED
    assert "the SuperNode's private key is provided for authentication" in log
    assert "requires a secure TLS connection" in log and "SuperNode ID:" not in log


@pytest.mark.slow
def test_a_supernode_trusting_another_ca_is_refused(secure_run):
    work = secure_run["work"]
    assert secure_run["exit_codes"]["wrong-ca"] != 0
    log = _log(work, "wrong-ca")
    assert "Failed to initialize the connection to the SuperLink" in log
    assert "CERTIFICATE_VERIFY_FAILED" in log and "unable to get local issuer certificate" in log
    assert "SuperNode ID:" not in log


@pytest.mark.slow
def test_an_expired_server_certificate_is_refused(certs, tmp_path):
    """A SuperLink whose certificate (signed by the CA the clients trust) expired yesterday:
    a SuperNode refuses it naming the expiry; the flwr CLI cannot register a key with it."""
    ca_key, ca_cert = tls.certificate_authority()
    expired = tls.CertFolder(tmp_path / "expired")
    tls.write_key_pem(expired.ca_key, ca_key)
    tls.write_cert_pem(expired.ca_cert, ca_cert)
    key, cert = tls.server_certificate(ca_key, ca_cert, days=1,
                                       not_before=dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=2))
    tls.write_key_pem(expired.server_key, key)
    tls.write_cert_pem(expired.server_cert, cert)
    home = tmp_path / "flwr-home"
    env = flower_environment(home)
    port, node_port = free_ports(2)
    with ProcessSet(tmp_path / "logs", env=env, also_marked_by=[f"FLWR_HOME={home}"]) as procs:
        start_superlink(procs, port=port, tls=expired.tls, enable_supernode_auth=True)
        write_connection(home, "expired", f"127.0.0.1:{port}", insecure=False, root_certificates=expired.ca_cert)
        with pytest.raises(FlowerError, match="Connection to the SuperLink is unavailable"):
            register_supernode(procs.env, "expired", certs.node_public_key("a1"))
        node = start_supernode(procs, name="supernode-a1", superlink=f"127.0.0.1:{port}", port=node_port,
                               node_config={"vehicle": "a1"}, root_certificates=expired.ca_cert,
                               auth_private_key=certs.node_private_key("a1"), max_retries=0)
        assert node.popen.wait(timeout=REFUSED_WITHIN) != 0
    log = node.log_path.read_text()
    assert "Exit Code: 305" in log and "Failed to initialize the connection to the SuperLink" in log
    assert "CERTIFICATE_VERIFY_FAILED" in log and "certificate has expired" in log
    assert "SuperNode ID:" not in log
    assert not pids_with_env(f"FLWR_HOME={home}")


@pytest.mark.slow
def test_an_unenrolled_vehicle_is_refused_and_the_quorum_goes_on_without_it(secure_run):
    work, result = secure_run["work"], secure_run["result"]
    # p1 was refused by the SuperLink: its key was never registered
    assert secure_run["exit_codes"]["p1"] != 0
    p1_log = _log(work, "supernode-p1")
    assert "[code: 2004] Failed to activate SuperNode" in p1_log and "SuperNode ID:" not in p1_log
    # the run went on with a1, recorded p1 as absent, and said so
    assert result.absent == ["p1"]
    assert json.loads((work / "result.json").read_text())["absent"] == ["p1"]
    assert (f"no node for vehicles ['p1'] within {QUORUM_CONNECT_TIMEOUT:g} s: the federation goes on with the 1 "
            "present ['a1'] (min-vehicles = 1)") in _log(work, "run")
    assert [(r.replied, r.missing, r.rejected) for r in result.history] == [(["a1"], {}, {})]
    # the coordinator personalizes the absent p1 itself, from the run's θ̂ (train/privacy_sweep)
    p1 = next(c for c in secure_run["clients"] if c.vehicle == "p1")
    setup = load_setup(SMOKE)
    models = method_models(setup, setup.method("personalized_mean"), secure_run["clients"], result)
    assert_params_close(p1.personalize(result.params).get_shared(), models["p1"].get_shared())


# -- certificates and the user command (no Flower process) ------------------------------------

def test_generated_certificates_chain_to_the_ca_and_name_the_hosts(tmp_path):
    folder = tls.generate(tmp_path / "certs", ["a1"], hosts=["10.0.0.5", "coordinator.lan"])
    ca = x509.load_pem_x509_certificate(folder.ca_cert.read_bytes())
    server = x509.load_pem_x509_certificate(folder.server_cert.read_bytes())
    server.verify_directly_issued_by(ca)
    assert tls.server_hosts(folder.server_cert) == ["10.0.0.5", "coordinator.lan"]
    for private in (folder.ca_key, folder.server_key, folder.node_private_key("a1")):
        assert private.stat().st_mode & 0o077 == 0, private  # private keys: owner only
    key = serialization.load_ssh_private_key(folder.node_private_key("a1").read_bytes(), None)
    public = serialization.load_ssh_public_key(folder.node_public_key("a1").read_bytes())
    assert key.curve.name == public.curve.name == "secp384r1"
    assert key.public_key().public_numbers() == public.public_numbers()
    before = {p: p.read_bytes() for p in folder.root.rglob("*") if p.is_file()}
    tls.generate(folder.root, ["a1", "p1"])  # a second call keeps every file, adds p1
    assert all(p.read_bytes() == data for p, data in before.items())
    assert folder.node_public_key("p1").is_file()
    folder.ca_key.unlink()
    folder.server_cert.unlink()
    with pytest.raises(FileNotFoundError, match="ca.crt and ca.key go together"):
        tls.generate(folder.root, ["a1"])


def test_certs_command_writes_the_folder_and_prints_the_deployment(tmp_path):
    done = _cli("certs", str(SMOKE), "--certs", str(tmp_path / "certs"), "--host", "10.0.0.5", results=tmp_path / "r")
    assert done.returncode == 0, done.stderr
    folder = tls.CertFolder(tmp_path / "certs")
    folder.check(["a1", "p1"])
    out = done.stdout
    assert f"--ssl-ca-certfile {folder.ca_cert} \\\n    --ssl-certfile {folder.server_cert} --ssl-keyfile {folder.server_key}" in out
    assert "--enable-supernode-auth" in out
    assert f"flwr supernode register {folder.node_public_key('p1')} drivefed" in out
    assert f"--superlink 10.0.0.5:9092 --root-certificates {folder.ca_cert}" in out
    assert f"--auth-supernode-private-key {folder.node_private_key('a1')}" in out
    # a local deployment dials 127.0.0.1, which this certificate does not name
    local = _cli("secure-local", str(SMOKE), "--certs", str(folder.root), results=tmp_path / "r")
    assert local.returncode == 1
    assert f"{folder.server_cert}: the certificate names ['10.0.0.5'], not 127.0.0.1" in local.stderr
