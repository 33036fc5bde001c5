"""``python -m federated flower {run,local,secure-local,certs} CONFIG``: the federation alone, on Flower.

- ``run``: Algorithm 1 and personalization for the config's fleet on a running SuperLink
  (``--superlink HOST:PORT``, TLS with ``--root-certificates CA.pem``) whose SuperNodes
  (one per vehicle) hold the data; without ``--superlink``, on the simulation engine.
  The coordinator needs the config only, no dataset.
- ``local``: the same on a SuperLink and one SuperNode per vehicle started here on
  127.0.0.1 (what ``run`` does across machines, on one), all stopped afterwards.
- ``secure-local``: ``local`` with TLS and SuperNode authentication, certificates and keys
  in ``--certs DIR`` (made there if missing; see ``federated.federation.flower.deploy``).
- ``certs``: make CA, server certificate (``--host``, repeatable) and one key pair per
  vehicle in ``--certs DIR`` and print the commands for a deployment across machines.

Writes ``--out`` (default ``$DRIVEFED_RESULTS/<experiment>/flower/<method>.json``): θ̂
after every round, the round records (who replied, was missing, rejected and why), θ_personal
per vehicle, the vehicles absent from the run (``[federated] min_vehicles``), the message
audit, timings. Exit status 0 done, 2 bad input, 1 failed run.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sim.base import signals
from sim.config.experiment import ConfigError

from federated.federation.flower import tls
from federated.federation.flower.deploy import SecureLocalDeployment, deployment_commands
from federated.federation.flower.federations import ExistingSuperLink, LocalDeployment, Simulation
from federated.federation.flower.launch import write_atomic
from federated.federation.strategy import FederationError



def _record(result) -> dict:
    as_lists = lambda params: {k: v.tolist() for k, v in params.items()}  # noqa: E731
    return {
        "params": as_lists(result.params),
        "rounds": [r.to_dict() for r in result.history],
        "round_params": [as_lists(p) for p in result.round_params],
        "personalized": {v: as_lists(p) for v, p in result.personalized.items()},
        "personalize_failed": result.personalize_failed,
        "fleet": result.fleet,
        "absent": result.absent,
        "seconds": result.seconds,
        "audit": result.audit,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m federated flower", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, text in (("run", "on a running SuperLink (or the simulation engine)"),
                       ("local", "on a SuperLink + one SuperNode per vehicle started on 127.0.0.1"),
                       ("secure-local", "as local, with TLS and SuperNode authentication")):
        cmd = sub.add_parser(name, help=f"federate the config's fleet {text}")
        cmd.add_argument("config", type=Path)
        cmd.add_argument("--method", default="federated",
                         help="the federated method to run (a registry name: federated, federated_mean, fedprox, "
                              "a [methods] or [plugins] one of the config; default federated)")
        cmd.add_argument("--out", type=Path, default=None, help="result JSON")
        cmd.add_argument("--round-timeout", type=float, default=None, help="s per round (default: config, else 600)")
        cmd.add_argument("--connect-timeout", type=float, default=120.0, help="s for every vehicle to connect")
        if name == "run":
            cmd.add_argument("--superlink", default=None, help="HOST:PORT of the SuperLink")
            cmd.add_argument("--root-certificates", type=Path, default=None, help="CA certificate (TLS)")
        if name == "secure-local":
            cmd.add_argument("--certs", type=Path, required=True, help="certificate folder (what is missing is made)")
    certs = sub.add_parser("certs", help="make certificates and vehicle keys, print the deployment commands")
    certs.add_argument("config", type=Path)
    certs.add_argument("--certs", type=Path, required=True, help="folder for CA, server certificate, node keys")
    certs.add_argument("--host", action="append", default=None,
                       help="address vehicles dial, for the server certificate (repeat; default 127.0.0.1, localhost)")
    certs.add_argument("--port", type=int, default=9092, help="SuperLink port in the printed commands")
    args = parser.parse_args(argv)

    with signals.held():  # torch's import cannot take a signal's exception (sim.base.signals.held)
        from federated.federation.flower.runner import run_fleet
    from federated.config import load_setup
    from sim.datasets.recorder import results_dir

    try:
        setup = load_setup(args.config)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if setup.experiment.segment_data:  # its cars come from its datasets, which a coordinator does not hold
        print(f"error: {args.config}: recorded: the cars of a [recorded] experiment come from its datasets, which "
              f"this coordinator does not read; run `make train CONFIG={args.config} RUNNER=flower`", file=sys.stderr)
        return 2
    if args.command in ("certs", "secure-local"):
        hosts = (args.host or tls.DEFAULT_HOSTS) if args.command == "certs" else tls.DEFAULT_HOSTS
        try:
            folder = tls.generate(args.certs, setup.experiment.vehicles, hosts)
        except (OSError, ValueError) as exc:
            print(f"error: {args.certs}: {exc}", file=sys.stderr)
            return 2
        if args.command == "certs":
            print(deployment_commands(folder, setup.experiment.vehicles, args.config.resolve(), hosts[0], args.port))
            return 0
    if args.command == "local":
        federation = LocalDeployment()
    elif args.command == "secure-local":
        federation = SecureLocalDeployment(folder)
    elif args.superlink:
        federation = ExistingSuperLink(args.superlink, args.root_certificates)
    else:
        federation = Simulation()
    if args.method not in setup.table or not setup.method(args.method).federated:
        federated = [m for m, spec in setup.table.items() if spec.federated and spec.personalization == "none"]
        print(f"error: {args.config}: --method: {args.method!r} is not a federated method (one of: "
              f"{', '.join(federated)})", file=sys.stderr)
        return 2
    out = args.out or results_dir() / setup.experiment.name / "flower" / f"{args.method}.json"
    try:
        result = run_fleet(setup, args.method, federation, round_timeout=args.round_timeout,
                           connect_timeout=args.connect_timeout, desc=f"{setup.experiment.name} {args.method}")
    except FederationError as exc:
        print(f"error: {args.config}: federation failed: {exc}", file=sys.stderr)
        for note in getattr(exc, "__notes__", []):
            print(note, file=sys.stderr)
        return 1
    write_atomic(out, json.dumps(_record(result), indent=1, sort_keys=True) + "\n")
    print(f"{setup.experiment.name}: wrote {out} ({len(result.history)} rounds, "
          f"{len(result.personalized)} personalized vehicles"
          + (f"; absent: {', '.join(result.absent)})" if result.absent else ")"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
