"""Command line: ``python -m sim generate CONFIG...``, ``python -m sim watch CONFIG VEHICLE SCENARIO``
``python -m sim export-pairs CONFIG [--out DIR]`` (an experiment's datasets as pairs files,
the ``[recorded] format = "pairs"`` layout, docs/own-data.md), ``python -m sim export-vtypes CONFIG``
(a trained ``[recorded]`` experiment's calibrated cars as SUMO ACC vTypes, docs/networks.md) and
``python -m sim traffic CONFIG``
(an experiment on a SUMO network with AVs attached: traffic.json and figures, docs/networks.md).

``generate`` validates every config (builds every leader profile, imports every
``[recorded]`` file) before it runs SUMO, then writes ``$DRIVEFED_RESULTS/<experiment>/data/``
per experiment, atomically; an experiment on recorded data runs no SUMO, and one on a SUMO
network (``[network]``) runs its network once and writes its AVs' stretches
(:mod:`sim.traffic.datasets`).
``watch`` replays one (vehicle, scenario) pair in sumo-gui through TraCI.
Exit status: 0 done, 2 bad input (config or profile file), 1 simulation failure or a
results folder that cannot be written (:class:`sim.base.atomic.WriteError`: one line naming the
path and the OS reason), 130 interrupted (SIGINT), 143 terminated (SIGTERM). Every failure
is one ``error:`` line on stderr, and the previous results stay as they were.
"""
from __future__ import annotations

import os
import sys

from sim.base.threads import one_thread_each

# sim's matrices are tiny (one follower's 7x22 map): BLAS threads only spin, and with
# --jobs N worker processes each process's spinning threads took ~2x the CPU (measured
# on exp4_fleet: 13.5 vs 6.2 s user). Set before numpy is imported.
one_thread_each()

import argparse
from pathlib import Path

from tqdm import tqdm

from sim.base.atomic import WriteError, check_folder
from sim.base.cli import exit_command, fail as _fail, run_main
from sim.config.experiment import ConfigError, load_config
from sim.sumo.engine import SimulationError
from sim.sumo.network import NetworkError
from sim.sumo.profiles import ProfileError


def cmd_generate(paths: list[Path], backend: str, n_jobs: int | None = None, runner: str = "local") -> int:
    from sim.datasets.generate import generate, jobs, leader_profiles
    from sim.recorded.importer import load_recorded, write_recorded
    from sim.datasets.recorder import results_dir
    from sim.datasets.sweep import sweep

    recorded = {}
    try:
        configs = [load_config(p) for p in paths]
        for cfg in configs:
            leader_profiles(cfg)
            if cfg.recorded is not None:  # import (and refuse) every recorded file before writing anything
                recorded[cfg.path] = load_recorded(cfg)
                for line in recorded[cfg.path].warnings:  # what the cleaning did beyond a small share of a file
                    tqdm.write(f"warning: {line}", file=sys.stderr)
    except (ConfigError, ProfileError) as exc:  # sim.recorded.openacc.OpenACCError is a ConfigError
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
    n_jobs = n_jobs or len(os.sched_getaffinity(0)) or 1  # all cores this process may use
    with tqdm(total=total, desc="scenarios", unit="run") as bar:
        def done(batch):
            bar.set_postfix_str(f"{batch.experiment}#{batch.index}")
            bar.update(sum(len(f) for f in batch.files))
        status = 0
        for cfg in configs:  # recorded experiments import their files (no SUMO), network ones run their network once
            if not cfg.segment_data:
                continue
            try:
                # a recorded experiment's files were imported above; a network experiment runs its network here
                folder = write_recorded(cfg, imp=recorded[cfg.path]) if cfg.path in recorded else generate(cfg)
            except (WriteError, SimulationError, NetworkError) as exc:
                status = _fail(f"{cfg.path}: {exc} (previous results of {cfg.name!r} left as they were)", 1)
            except ConfigError as exc:  # a vType or detector the network does not have
                status = _fail(str(exc), 2)
            else:
                tqdm.write(f"{cfg.name}: wrote {folder}")
        simulated = [cfg for cfg in configs if not cfg.segment_data]
        if not simulated:
            return status
        try:
            outcome = sweep(simulated, jobs=n_jobs, runner=runner, backend=backend, on_batch_done=done)
        except (SimulationError, NetworkError, WriteError) as exc:
            return _fail(f"{exc}", 1)
    for cfg in simulated:
        result = outcome[cfg.name]
        if isinstance(result, str):
            status = _fail(f"{cfg.path}: {result} (previous results of {cfg.name!r} left as they were)", 1)
        else:
            tqdm.write(f"{cfg.name}: wrote {result}")
    return status


def cmd_watch(path: Path, vehicle: str, scenario: str, delay_ms: int) -> int:
    from sim.sumo.controllers import LinearACC
    from sim.sumo.engine import Follower, simulate
    from sim.datasets.generate import pair_seed
    from sim.sumo.profiles import leader_speeds

    try:
        cfg = load_config(path)
        if vehicle not in cfg.vehicles:
            raise ConfigError(f"{path}: vehicles: no vehicle {vehicle!r} (defined: {', '.join(cfg.vehicles)})")
        if scenario not in cfg.profiles:
            raise ConfigError(f"{path}: profiles: no scenario {scenario!r} (defined: {', '.join(cfg.profiles)})")
        speeds = leader_speeds(cfg.profiles[scenario], cfg.step_length)
        if getattr(cfg.vehicle_class(vehicle), "model", "linear_acc") == "sumo":
            raise ConfigError(f"{path}: vehicles.{vehicle}: watch drives Eq. 1-2 classes only (its class is SUMO-native)")
    except (ConfigError, ProfileError) as exc:
        return _fail(str(exc), 2)
    seed = pair_seed(cfg.seed, vehicle, scenario)
    try:
        simulate(speeds, [Follower(vehicle, LinearACC(cfg.vehicle_class(vehicle), seed=seed))],
                 step_length=cfg.step_length, seed=seed, backend="traci", gui=True, gui_delay_ms=delay_ms)
    except (SimulationError, NetworkError) as exc:
        return _fail(str(exc), 1)
    return 0


def cmd_export_pairs(path: Path, out: Path | None) -> int:
    """Write ``results/<exp>/data/`` of CONFIG as pairs files (default folder ``results/<exp>/pairs/``)."""
    from sim.recorded.pairs_format import export_pairs
    from sim.datasets.recorder import results_dir

    try:
        cfg = load_config(path)
        folder = out if out is not None else results_dir() / cfg.name / "pairs"
        written = export_pairs(cfg, results_dir() / cfg.name / "data", folder)
    except ConfigError as exc:  # sim.recorded.pairs_format.PairsError is a ConfigError
        return _fail(str(exc), 2)
    except WriteError as exc:
        return _fail(str(exc), 1)
    print(f"{cfg.name}: wrote {len(written) - 1} pairs file(s) and {written[-1].name} to {folder}")
    return 0


def cmd_export_vtypes(path: Path, length: float) -> int:
    """Write ``results/<exp>/vtypes.add.xml`` and ``vtypes.json`` (sim.recorded.vtypes) of a trained recorded experiment."""
    from sim.base.atomic import write_atomic
    from sim.datasets.recorder import results_dir
    from sim.recorded.vtypes import check_length, export_vtypes
    import json

    try:
        check_length(length, "--length")
        cfg = load_config(path)
        if cfg.recorded is None:
            raise ConfigError(f"{path}: recorded: missing (export-vtypes maps the calibrated cars of a [recorded] experiment)")
        xml, record = export_vtypes(cfg.name, results_dir(), length, config=cfg)
    except ConfigError as exc:
        return _fail(str(exc), 2)
    except SimulationError as exc:
        return _fail(str(exc), 1)
    folder = results_dir() / cfg.name
    try:
        write_atomic(folder / "vtypes.add.xml", xml)
        write_atomic(folder / "vtypes.json", json.dumps(record, indent=1, sort_keys=True) + "\n")
    except WriteError as exc:
        return _fail(str(exc), 1)
    print(f"{'car':<16} {'lag-free':>9} {'calibrated':>11} {'lag s':>6} {'min v':>6}   speed RMSE m/s, SUMO ACC vs the law")
    for car, c in record["cars"].items():
        print(f"{car:<16} {c['lag_free']['speed_rmse']:>9.4f} {c['as_calibrated']['speed_rmse']:>11.4f} "
              f"{c['actuator_lag']:>6.2f} {c['min_speed']:>6.1f}")
    print(f"{cfg.name}: wrote {folder / 'vtypes.add.xml'} and vtypes.json")
    return 0


def cmd_traffic(path: Path, n_jobs: int) -> int:
    """Run a ``[network]`` experiment (sim.traffic.study): results/<exp>/traffic.json and traffic/*.png."""
    from sim.datasets.recorder import results_dir
    from sim.traffic.study import plan, run_study, write_study

    try:
        cfg = load_config(path)
        if cfg.network is None:
            raise ConfigError(f"{path}: network: missing (python -m sim traffic runs an experiment on a SUMO network; "
                              "see docs/networks.md)")
    except ConfigError as exc:
        return _fail(str(exc), 2)
    folder = results_dir() / cfg.name
    try:
        check_folder(folder)
    except WriteError as exc:
        return _fail(str(exc), 1)
    total = len(plan(cfg))
    with tqdm(total=total, desc="network runs", unit="run") as bar:
        def done(run):
            bar.set_postfix_str(f"{run.av_class or 'human'}x{run.penetration}" if run.penetration is not None else "")
            bar.update(1)
        try:
            runs = run_study(cfg, jobs=n_jobs, on_done=done)
        except ConfigError as exc:  # a vType or detector the network does not have
            return _fail(str(exc), 2)
        except (SimulationError, NetworkError) as exc:
            return _fail(f"{cfg.path}: {exc}", 1)
    try:
        written = write_study(folder, cfg, runs)
    except WriteError as exc:
        return _fail(str(exc), 1)
    for run in runs:
        m = run.metrics
        who = "all human" if not run.penetration else f"{run.penetration} x {run.av_class}"
        if run.penetration is None:
            who = f"{m.avs} AVs"
        tqdm.write(f"{cfg.name}: {who}: mean speed {m.mean_speed:.2f} m/s, speed std {m.speed_std:.2f} m/s, "
                   f"throughput {m.throughput:.0f} veh/h, collisions {m.collisions}, leader changes {m.leader_changes}")
    tqdm.write(f"{cfg.name}: wrote {written} and {written.parent / 'traffic'}/")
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
    gen.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    gen.add_argument("--runner", choices=("local", "ray"), default="local",
                     help="local process pool, or Ray ($RAY_ADDRESS, else a local instance)")
    watch = sub.add_parser("watch", help="watch one (vehicle, scenario) pair in sumo-gui (TraCI)")
    watch.add_argument("config", type=Path)
    watch.add_argument("vehicle")
    watch.add_argument("scenario")
    watch.add_argument("--delay", type=int, default=100, help="ms between steps in the GUI")
    exp = sub.add_parser("export-pairs", help="write an experiment's datasets as pairs files (docs/own-data.md)")
    exp.add_argument("config", type=Path)
    exp.add_argument("--out", type=Path, default=None, help="folder to write (default: results/<exp>/pairs)")
    vt = sub.add_parser("export-vtypes", help="a trained recorded experiment's calibrated cars as SUMO ACC vTypes")
    vt.add_argument("config", type=Path)
    vt.add_argument("--length", type=float, default=5.0, help="vehicle length in the vTypes (m, default 5)")
    traffic = sub.add_parser("traffic", help="run an experiment on a SUMO network with AVs (docs/networks.md)")
    traffic.add_argument("config", type=Path)
    traffic.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    args = parser.parse_args(argv)
    if args.command == "traffic":
        return cmd_traffic(args.config, args.jobs)
    if args.command == "generate":
        return cmd_generate(args.configs, args.backend, args.jobs, args.runner)
    if args.command == "export-vtypes":
        return cmd_export_vtypes(args.config, args.length)
    if args.command == "export-pairs":
        return cmd_export_pairs(args.config, args.out)
    return cmd_watch(args.config, args.vehicle, args.scenario, args.delay)


if __name__ == "__main__":
    exit_command(main)
