"""Command line: ``python -m federated {train,replay} CONFIG...`` and ``python -m federated flower {run,local} CONFIG``.

Exit status (as ``python -m sim``, :mod:`sim.cli`): 0 done, 2 bad input, 1 a failure
(training, SUMO, or results that cannot be written), 130 SIGINT, 143 SIGTERM; every
failure is one ``error:`` line on stderr and leaves the previous results as they were.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sim.cli import run_main


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the command; interrupts end in one line and exit 130 / 143."""
    return run_main(lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    parser = argparse.ArgumentParser(prog="python -m federated")
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="train local, pooled, federated and personalized models")
    train.add_argument("configs", nargs="+", type=Path)
    train.add_argument("--runner", default=None, help="inprocess (default) or flower; overrides the config")
    replay = sub.add_parser("replay", help="closed-loop replay of the learned models in SUMO")
    replay.add_argument("configs", nargs="+", type=Path)
    flower = sub.add_parser("flower", add_help=False,
                            help="the federation alone on Flower: flower {run,local} CONFIG ... (flower --help)")
    flower.add_argument("args", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    if args.command == "flower":
        from federated.federation.flower.__main__ import main as flower_main

        return flower_main(args.args)
    if args.command == "train":
        from federated.pipelines.train import train_main

        return train_main(args.configs, runner=args.runner)
    from federated.pipelines.replay import replay_main

    return replay_main(args.configs)


if __name__ == "__main__":
    sys.exit(main())
