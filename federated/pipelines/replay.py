"""``make replay``: closed-loop replay of every learned model (:mod:`federated.replay.closed_loop`),
its figures, replay.json and the rebuilt report.md, swapped in together with the rest of
the experiment's outputs (:mod:`federated.outputs`). ``test = []``: nothing to replay, a
note on stdout and exit 0, results untouched."""
from __future__ import annotations

import logging
import shutil
from collections.abc import Sequence
from pathlib import Path

from sim.base.atomic import WriteError, check_folder, write_atomic
from sim.base.cli import run_each
from sim.config.experiment import ConfigError, load_config
from sim.sumo.engine import SimulationError
from sim.sumo.profiles import ProfileError
from sim.datasets.recorder import largest_first, results_dir

from federated.data import DataError
from federated.outputs import FOLDER as OUTPUTS_FOLDER, check_writable, staged_outputs
from federated.records import record_text
from federated.replay.closed_loop import NothingToReplay, ReplayError, ReplayOutcome, replay_experiment
from federated.replay.recorded import replay_recorded
from federated.report.document import write_report
from federated.report.replay_figures import FIGURE_DIR, render_replay_figures
from federated.report.roles import ReportMethods

log = logging.getLogger("federated.pipelines.replay")


def write_outputs(exp_dir: Path, outcome: ReplayOutcome) -> None:
    """figures/replay/ (new), replay.json, then report.md: staged with the rest, swapped in with one rename."""
    table = ReportMethods.of_setup(outcome.setup) if outcome.setup is not None else None
    pngs = render_replay_figures(outcome.experiment, outcome.record["methods"], outcome.traces, outcome.runs,
                                 outcome.experiment.step_length, table)
    with staged_outputs(exp_dir) as stage:
        shutil.rmtree(stage / "figures" / FIGURE_DIR, ignore_errors=True)
        for name, png in pngs.items():
            write_atomic(stage / "figures" / name, png)
        write_atomic(stage / "replay.json", record_text(outcome.record))
        if (stage / "metrics.json").is_file():
            write_report(stage)
        else:
            log.warning("%s: no metrics.json, report.md not rebuilt", exp_dir)


def replay_one(config_path: Path, progress: bool = True) -> Path:
    exp_dir = results_dir() / Path(config_path).stem
    check_folder(exp_dir / OUTPUTS_FOLDER)  # a file where the results folder should be: exit 1, not "no models"
    exp = load_config(Path(config_path))
    if exp.segment_data:  # a [recorded] or [network] experiment: behind the recorded leaders
        outcome = replay_recorded(Path(config_path), progress=progress, before_runs=lambda: check_writable(exp_dir))
    else:
        outcome = replay_experiment(Path(config_path), progress=progress, before_runs=lambda: check_writable(exp_dir))
    write_outputs(exp_dir, outcome)
    return exp_dir


def replay_main(configs: Sequence[Path], jobs: int = 1) -> int:
    """CLI entry (``python -m federated replay``): 0 on success or nothing to replay, 2 on bad
    input, 1 on a SUMO failure or results that cannot be written; ``jobs > 1``: the experiments on
    that many processes, largest datasets first (:func:`sim.base.cli.run_each`)."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    paths = [Path(p) for p in configs]
    return run_each(largest_first(paths) if jobs > 1 else paths, replay_status, jobs, "replay")


def replay_status(path: Path) -> tuple[int, str]:
    """:func:`replay_one` as (exit status, the line to print): what the CLI runs per config."""
    try:
        out = replay_one(path)
    except NothingToReplay as exc:
        return 0, f"{path.stem}: {exc}"
    except (ConfigError, ProfileError, ReplayError, DataError) as exc:
        return 2, str(exc)
    except SimulationError as exc:
        return 1, f"{path}: SUMO failed during replay: {exc}"
    except WriteError as exc:
        return 1, f"{exc} (previous results of {path.stem!r} left as they were)"
    return 0, f"{path.stem}: wrote {out}/replay.json, figures/{FIGURE_DIR}/, report.md"
