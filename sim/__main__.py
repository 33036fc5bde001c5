"""Command line: ``python -m sim generate CONFIG...`` and ``python -m sim watch CONFIG VEHICLE SCENARIO``.

``generate`` validates every config (and builds every leader profile) before it runs
SUMO, then writes ``$DRIVEFED_RESULTS/<experiment>/data/`` per experiment, atomically.
``watch`` replays one (vehicle, scenario) pair in sumo-gui through TraCI.
Exit status: 0 done, 2 bad input (config or profile file), 1 simulation failure or a
results folder that cannot be written (:class:`sim.atomic.WriteError`: one line naming the
path and the OS reason), 130 interrupted (SIGINT), 143 terminated (SIGTERM). Every failure
is one ``error:`` line on stderr, and the previous results stay as they were.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from sim.atomic import WriteError, check_folder
from sim.cli import fail as _fail, run_main
from sim.config import ConfigError, load_config
from sim.engine import SimulationError
from sim.network import NetworkError
from sim.profiles import ProfileError


def cmd_generate(paths: list[Path], backend: str) -> int:
    from sim.generate import generate, jobs, leader_profiles
    from sim.recorder import results_dir

    try:
        configs = [load_config(p) for p in paths]
        for cfg in configs:
            leader_profiles(cfg)
    except (ConfigError, ProfileError) as exc:
        return _fail(str(exc), 2)
    names = [c.name for c in configs]
    if len(set(names)) != len(names):
        return _fail(f"two configs name the same experiment: {names}", 2)
    try:
        for cfg in configs:
            check_folder(results_dir() / cfg.name / "data")
    except WriteError as exc:
        return _fail(str(exc), 1)
    total = sum(len(jobs(c)) for c in configs)
    with tqdm(total=total, desc="scenarios", unit="run") as bar:
        for cfg in configs:
            def done(job, cfg=cfg):
                bar.set_postfix_str(f"{cfg.name}: {job.vehicle}/{job.scenario}")
                bar.update()
            try:
                folder = generate(cfg, backend=backend, on_job_done=done)
            except (SimulationError, NetworkError, WriteError) as exc:
                return _fail(f"{cfg.path}: {exc} (previous results of {cfg.name!r} left as they were)", 1)
            tqdm.write(f"{cfg.name}: wrote {folder}")
    return 0


def cmd_watch(path: Path, vehicle: str, scenario: str, delay_ms: int) -> int:
    from sim.controllers import LinearACC
    from sim.engine import Follower, simulate
    from sim.generate import pair_seed
    from sim.profiles import leader_speeds

    try:
        cfg = load_config(path)
        if vehicle not in cfg.vehicles:
            raise ConfigError(f"{path}: vehicles: no vehicle {vehicle!r} (defined: {', '.join(cfg.vehicles)})")
        if scenario not in cfg.profiles:
            raise ConfigError(f"{path}: profiles: no scenario {scenario!r} (defined: {', '.join(cfg.profiles)})")
        speeds = leader_speeds(cfg.profiles[scenario], cfg.step_length)
    except (ConfigError, ProfileError) as exc:
        return _fail(str(exc), 2)
    seed = pair_seed(cfg.seed, vehicle, scenario)
    try:
        simulate(speeds, [Follower(vehicle, LinearACC(cfg.vehicle_class(vehicle), seed=seed))],
                 step_length=cfg.step_length, seed=seed, backend="traci", gui=True, gui_delay_ms=delay_ms)
    except (SimulationError, NetworkError) as exc:
        return _fail(str(exc), 1)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the command; interrupts end in one line and exit 130 / 143."""
    return run_main(lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("generate", help="simulate every (vehicle, scenario) pair, write datasets")
    gen.add_argument("configs", nargs="+", type=Path)
    gen.add_argument("--backend", choices=("libsumo", "traci"), default="libsumo")
    watch = sub.add_parser("watch", help="watch one (vehicle, scenario) pair in sumo-gui (TraCI)")
    watch.add_argument("config", type=Path)
    watch.add_argument("vehicle")
    watch.add_argument("scenario")
    watch.add_argument("--delay", type=int, default=100, help="ms between steps in the GUI")
    args = parser.parse_args(argv)
    if args.command == "generate":
        return cmd_generate(args.configs, args.backend)
    return cmd_watch(args.config, args.vehicle, args.scenario, args.delay)


if __name__ == "__main__":
    sys.exit(main())
