"""Where a Flower run goes: the simulation engine, real processes here, or a SuperLink elsewhere.

Each federation starts what it needs (into the caller's :class:`ProcessSet`, which stops
it all afterwards), writes the SuperLink connection into ``$FLWR_HOME/config.toml`` and
returns the :class:`Connection` that ``flwr run`` uses.

- :class:`Simulation` (the default of ``make train RUNNER=flower``): a SuperLink in
  simulation mode on a free loopback port; Flower's Ray engine runs one virtual node per
  vehicle (``num-supernodes`` = fleet size, set per run).
- :class:`LocalDeployment`: a deployment SuperLink plus one ``flower-supernode`` process
  per vehicle, all on 127.0.0.1 with free ports, insecure (what the deployment test
  runs; a multi-machine fleet runs the same programs with other addresses and TLS).
  With TLS and SuperNode authentication: :class:`federated.federation.flower.deploy.SecureLocalDeployment`.
- :class:`ExistingSuperLink`: a SuperLink (and SuperNodes) someone else runs; nothing
  is started.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from federated.federation.flower.launch import READY_TIMEOUT, start_superlink, start_supernode, wait_connected, write_connection
from federated.federation.flower.processes import ProcessError, ProcessSet, free_ports

CONNECTION = "drivefed"
_PORT_ATTEMPTS = 3  # a free port can be taken between picking and binding it


@dataclass(frozen=True)
class Connection:
    """A named SuperLink connection and the per-run federation config (simulation only)."""

    name: str
    address: str
    federation_config: dict | None = None


def with_free_ports(procs: ProcessSet, count: int, start):
    """Call ``start(ports)`` with fresh free ports; if a program fails (e.g. a port was
    taken between picking and binding it), stop what this attempt started and retry."""
    error: ProcessError | None = None
    for _ in range(_PORT_ATTEMPTS):
        before = len(procs.procs)
        try:
            return start(free_ports(count))
        except ProcessError as exc:
            error = exc
            for proc in procs.procs[before:]:
                procs.stop_one(proc)
    raise error


@dataclass(frozen=True)
class Simulation:
    """Flower's simulation engine (Ray) behind a SuperLink we start and stop.

    ``client_cpus``: CPUs Ray reserves per virtual node, i.e. Ray runs ⌊cores /
    client_cpus⌋ worker processes, each importing torch and drivefed (~3 s of CPU) and
    holding the clients it built. Flower's default, 2, is kept: on this 2-core machine one
    worker beat two (smoke run 28 s vs 37 s; ServerApp connect step 7.7 s vs 12.5 s).
    """

    client_cpus: int = 2
    ready_timeout: float = READY_TIMEOUT
    #: messages kept pushed and unanswered (federated.federation.flower.grid: the engine's
    #: per-sweep cost grows with nodes × stored messages); ample for its few Ray workers
    in_flight: int = 64

    def start(self, procs: ProcessSet, home: Path, vehicles: Sequence[str]) -> Connection:
        def launch(ports):
            start_superlink(procs, port=ports[0], simulation=True, ready_timeout=self.ready_timeout)
            return ports[0]

        port = with_free_ports(procs, 1, launch)
        address = f"127.0.0.1:{port}"
        write_connection(home, CONNECTION, address)
        config = {"num-supernodes": len(vehicles), "client-resources-num-cpus": self.client_cpus}
        return Connection(CONNECTION, address, config)


@dataclass(frozen=True)
class LocalDeployment:
    """A deployment SuperLink and one SuperNode per vehicle on 127.0.0.1 (insecure).

    Each node's config is ``vehicle = "<name>"`` plus ``node_config`` (keys for every
    node) plus ``per_vehicle[name]`` (e.g. its own ``results-dir``, as on its own machine).
    """

    node_config: Mapping[str, str] = field(default_factory=dict)
    per_vehicle: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    ready_timeout: float = READY_TIMEOUT

    def start(self, procs: ProcessSet, home: Path, vehicles: Sequence[str]) -> Connection:
        def launch(ports):
            start_superlink(procs, port=ports[0], simulation=False, ready_timeout=self.ready_timeout)
            superlink = f"127.0.0.1:{ports[0]}"
            nodes = [start_supernode(procs, name=f"supernode-{vehicle}", superlink=superlink, port=port,
                                     node_config={**self.node_config, **self.per_vehicle.get(vehicle, {}), "vehicle": vehicle},
                                     ready_timeout=self.ready_timeout)
                     for vehicle, port in zip(vehicles, ports[1:])]
            wait_connected(procs, nodes, self.ready_timeout)
            return superlink

        address = with_free_ports(procs, 1 + len(vehicles), launch)
        write_connection(home, CONNECTION, address)
        return Connection(CONNECTION, address)


@dataclass(frozen=True)
class ExistingSuperLink:
    """A SuperLink at ``address`` (``host:port``) run by someone else, with its SuperNodes.

    TLS: ``root_certificates`` is the CA certificate to verify it with; without it the
    connection is insecure (loopback or a trusted network only).
    """

    address: str
    root_certificates: Path | None = None

    def start(self, procs: ProcessSet, home: Path, vehicles: Sequence[str]) -> Connection:
        write_connection(home, CONNECTION, self.address, insecure=self.root_certificates is None,
                         root_certificates=self.root_certificates)
        return Connection(CONNECTION, self.address)
