"""An authenticated TLS deployment: SuperLink with TLS and ``--enable-supernode-auth``, the
vehicles' public keys registered with the ``flwr`` CLI, one SuperNode per vehicle with its
private key and the CA (Flower 1.42).

- :class:`SecureLocalDeployment`: all of it on 127.0.0.1 with free ports (a federation for
  :func:`federated.federation.flower.runner.run_spec`, like :class:`~federated.federation.flower.federations.LocalDeployment`).
- :func:`register_supernode`: ``flwr supernode register KEY.pub CONNECTION`` (the SuperLink
  refuses a SuperNode whose public key was not registered: ``[code: 2004] Failed to
  activate SuperNode``; Fleet-side self-registration is disabled with the flag).
- :func:`deployment_commands`: the commands that do the same across machines, for a
  certificate folder made by :func:`federated.federation.flower.tls.generate`.
"""
from __future__ import annotations

import shlex
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from federated.federation.flower.federations import CONNECTION, Connection, with_free_ports
from federated.federation.flower.launch import (READY_TIMEOUT, FlowerError, flwr_cli, json_output, config_arg, start_superlink,
                                     start_supernode, wait_connected, write_connection)
from federated.federation.flower.processes import ProcessSet
from federated.federation.flower.tls import CertFolder, server_hosts


def register_supernode(env: Mapping[str, str], connection: str, public_key: Path, name: str | None = None) -> int:
    """Register one SuperNode's public key (OpenSSH format) with the SuperLink behind
    ``connection`` (named in ``$FLWR_HOME/config.toml``); returns the node id Flower assigns."""
    args = ["supernode", "register", str(public_key), connection, "--format", "json"]
    if name:
        args += ["--name", name]
    what = f"registering SuperNode key {public_key}"
    out = json_output(flwr_cli(env, args, what), what)
    if not out.get("success") or out.get("node-id") is None:
        raise FlowerError(f"{what} failed: {out}")
    return int(out["node-id"])


@dataclass(frozen=True)
class SecureLocalDeployment:
    """A TLS SuperLink with SuperNode authentication and one authenticated SuperNode per
    vehicle, on 127.0.0.1 (``certs`` from :func:`federated.federation.flower.tls.generate`; its server
    certificate must name 127.0.0.1). Node config as in ``LocalDeployment``.

    After :meth:`start`, the SuperLink's address is in the connection; the registered node
    ids are logged in the work folder's ``registered.log``.
    """

    certs: CertFolder
    node_config: Mapping[str, str] = field(default_factory=dict)
    per_vehicle: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    ready_timeout: float = READY_TIMEOUT

    def start(self, procs: ProcessSet, home: Path, vehicles: Sequence[str]) -> Connection:
        self.certs.check(vehicles)
        hosts = server_hosts(self.certs.server_cert)
        if "127.0.0.1" not in hosts:
            raise FlowerError(f"{self.certs.server_cert}: the certificate names {hosts}, not 127.0.0.1, which a local"
                              " deployment dials; make one for 127.0.0.1 in another folder")

        def launch(ports):
            start_superlink(procs, port=ports[0], tls=self.certs.tls, enable_supernode_auth=True,
                            ready_timeout=self.ready_timeout)
            superlink = f"127.0.0.1:{ports[0]}"
            write_connection(home, CONNECTION, superlink, insecure=False, root_certificates=self.certs.ca_cert)
            lines = []
            for vehicle in vehicles:
                node_id = register_supernode(procs.env, CONNECTION, self.certs.node_public_key(vehicle), vehicle)
                lines.append(f"{vehicle} {node_id}")
            (procs.log_dir / "registered.log").write_text("\n".join(lines) + "\n")
            nodes = [start_supernode(procs, name=f"supernode-{vehicle}", superlink=superlink, port=port,
                                     node_config={**self.node_config, **self.per_vehicle.get(vehicle, {}), "vehicle": vehicle},
                                     root_certificates=self.certs.ca_cert,
                                     auth_private_key=self.certs.node_private_key(vehicle),
                                     ready_timeout=self.ready_timeout)
                     for vehicle, port in zip(vehicles, ports[1:])]
            wait_connected(procs, nodes, self.ready_timeout)
            return superlink

        address = with_free_ports(procs, 1 + len(vehicles), launch)
        return Connection(CONNECTION, address)


def deployment_commands(certs: CertFolder, vehicles: Sequence[str], config: Path, superlink_host: str,
                        port: int = 9092) -> str:
    """Shell commands for the coordinator and each vehicle machine (paths as in ``certs``;
    on another machine, the copied files' paths)."""
    q = lambda p: shlex.quote(str(p))  # noqa: E731
    address = f"{superlink_host}:{port}"
    lines = [
        f"# Certificates in {certs.root}. Copy ca.crt to every machine; server.pem and server.key",
        "# stay on the coordinator, nodes/<vehicle> (private key) goes to that vehicle only;",
        "# ca.key signs certificates and stays offline.",
        "",
        "# 1 - coordinator: the SuperLink (TLS + SuperNode authentication)",
        f"flower-superlink --host 0.0.0.0 --port {port} --ssl-ca-certfile {q(certs.ca_cert)} \\",
        f"    --ssl-certfile {q(certs.server_cert)} --ssl-keyfile {q(certs.server_key)} \\",
        "    --enable-supernode-auth --disable-runtime-dependency-installation",
        "",
        "# 2 - coordinator: register each vehicle's public key; the connection in $FLWR_HOME/config.toml:",
        "#   [superlink]",
        '#   default = "drivefed"',
        "#   [superlink.drivefed]",
        f'#   address = "{address}"',
        f'#   root-certificates = "{certs.ca_cert}"',
    ]
    lines += [f"flwr supernode register {q(certs.node_public_key(v))} drivefed --name {q(v)}" for v in vehicles]
    lines += ["", "# 3 - on each vehicle's machine, with ca.crt and its own key (paths there); its data in",
              '#     results-dir (absolute; add results-dir="..." to --node-config), else $DRIVEFED_RESULTS or ./results']
    for vehicle in vehicles:
        node_config = config_arg({"vehicle": vehicle, "experiment": str(config)})
        lines += [f"flower-supernode --superlink {address} --root-certificates {q(certs.ca_cert)} \\",
                  f"    --auth-supernode-private-key {q(certs.node_private_key(vehicle))} \\",
                  f"    --node-config {q(node_config)}"]
    lines += ["", "# 4 - coordinator: the run",
              f"python -m federated flower run {q(config)} --superlink {address} --root-certificates {q(certs.ca_cert)}"]
    return "\n".join(lines)
