"""Command line: ``python -m federated {train,replay} CONFIG...``, ``python -m federated docs`` (the results
page and the README's table from every experiment's results) and ``python -m federated flower {run,local} CONFIG``.

Exit status (as ``python -m sim``, :mod:`sim.base.cli`): 0 done, 2 bad input, 1 a failure
(training, SUMO, or results that cannot be written), 130 SIGINT, 143 SIGTERM; every
failure is one ``error:`` line on stderr and leaves the previous results as they were.
A signal while the pipeline's modules load (torch, whose import aborts the process on a
Python exception) is held until they are loaded (:func:`sim.base.signals.held`).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sim.base.threads import one_thread_each

one_thread_each()  # before numpy and torch are imported (sim.base.threads: the measured cost of more)

from sim.base import signals  # noqa: E402
from sim.base.cli import exit_command, run_main  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the command; interrupts end in one line and exit 130 / 143."""
    return run_main(lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    parser = argparse.ArgumentParser(prog="python -m federated")
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="train local, pooled, federated and personalized models")
    train.add_argument("configs", nargs="+", type=Path)
    train.add_argument("--runner", default=None, help="inprocess (default) or flower; overrides the config")
    train.add_argument("--jobs", type=int, default=1, help="experiments trained at once, each in its own process (default 1)")
    replay = sub.add_parser("replay", help="closed-loop replay of the learned models in SUMO")
    replay.add_argument("configs", nargs="+", type=Path)
    replay.add_argument("--jobs", type=int, default=1, help="experiments replayed at once, each in its own process (default 1)")
    docs = sub.add_parser("docs", help="write docs/results.md and the README's results table from $DRIVEFED_RESULTS "
                                       "(when it holds every experiment of scenarios/; else $DRIVEFED_RESULTS/results.md)")
    docs.add_argument("--out", type=Path, default=None,
                      help="write the results page here, whatever the results hold (default: docs/results.md when "
                           "every experiment of scenarios/ has results, else $DRIVEFED_RESULTS/results.md)")
    docs.add_argument("--readme", type=Path, default=None,
                      help="rewrite this README's table between the results markers, whatever the results hold "
                           "(default: README.md, with docs/results.md)")
    flower = sub.add_parser("flower", add_help=False,
                            help="the federation alone on Flower: flower {run,local} CONFIG ... (flower --help)")
    flower.add_argument("args", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    if args.command == "flower":
        with signals.held():  # torch's import cannot take a signal's exception: the module docstring
            from federated.federation.flower.__main__ import main as flower_main

        return flower_main(args.args)
    if args.command == "docs":
        return _docs(args.out, args.readme)
    if args.command == "train":
        if args.jobs <= 1 or len(args.configs) == 1:
            bad = _config_error(args.configs[0], args.runner)  # what train_main would stop at first
            if bad is not None:
                return bad
        with signals.held():
            from federated.pipelines.train import train_main

        return train_main(args.configs, runner=args.runner, jobs=args.jobs)
    with signals.held():
        from federated.pipelines.replay import replay_main

    return replay_main(args.configs, jobs=args.jobs)


def _config_error(path: Path, runner: str | None) -> int | None:
    """The exit status of a config that does not load (its ``error:`` line printed), else None.

    The first thing ``train`` does with a config is :func:`federated.config.load_setup`; run here
    before the pipeline's imports (torch, the GP, the figures: ~4 s), a bad config is answered in
    a fraction of a second, with the same line and status."""
    from sim.base.cli import fail
    from sim.config.experiment import ConfigError

    from federated.config import load_setup

    try:
        load_setup(path, runner)
    except ConfigError as exc:
        return fail(str(exc), 2)
    return None


#: the tracked pages of ``docs`` (relative to the checkout it runs in), and where the experiments they cover are
PAGE, README, SCENARIOS = Path("docs/results.md"), Path("README.md"), Path("scenarios")


def _docs(out: Path | None, readme: Path | None) -> int:
    """The results page and the README's table; the tracked pages only from every shipped experiment's results
    (:mod:`federated.report.results_page`)."""
    from sim.base.atomic import WriteError
    from sim.base.cli import fail
    from sim.datasets.recorder import results_dir

    with signals.held():  # matplotlib's and torch's native modules load here too
        from federated.report.results_page import ResultsPageError, missing_results, shipped_experiments, write_pages

    root = results_dir()
    expected = shipped_experiments(SCENARIOS) if out is None and readme is None else []
    missing = missing_results(root, expected)
    if out is None and readme is None:
        out, readme = (root / "results.md", None) if missing else (PAGE, README)
    try:
        written = write_pages(root, out, readme)
    except (ResultsPageError, ValueError, KeyError) as exc:
        return fail(f"{exc}" if isinstance(exc, ResultsPageError) else f"{root}: unreadable results ({exc!r})", 2)
    except WriteError as exc:
        return fail(str(exc), 1)
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        print(f"note: {root} holds results of {len(expected) - len(missing)} of the {len(expected)} experiments of "
              f"{SCENARIOS}/ (missing: {shown}): wrote {out}; {PAGE} and {README} are left as they are (they are "
              "rewritten from a full set of results: make reproduce)", file=sys.stderr)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    exit_command(main)
