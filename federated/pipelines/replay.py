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
from sim.base.cli import fail
from sim.config.experiment import ConfigError, load_config
from sim.sumo.engine import SimulationError
from sim.sumo.profiles import ProfileError
from sim.datasets.recorder import results_dir

from federated.data import DataError
from federated.outputs import FOLDER as OUTPUTS_FOLDER, check_writable, staged_outputs
from federated.records import record_text
from federated.replay.closed_loop import NothingToReplay, ReplayError, ReplayOutcome, replay_experiment
from federated.replay.recorded import replay_recorded
from federated.report.document import write_report
from federated.report.replay_figures import FIGURE_DIR, render_replay_figures

log = logging.getLogger("federated.pipelines.replay")


def write_outputs(exp_dir: Path, outcome: ReplayOutcome) -> None:
    """figures/replay/ (new), replay.json, then report.md: staged with the rest, swapped in with one rename."""
    pngs = render_replay_figures(outcome.experiment, outcome.record["methods"], outcome.traces, outcome.runs,
                                 outcome.experiment.step_length)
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


def replay_main(configs: Sequence[Path]) -> int:
    """CLI entry (``python -m federated replay``): 0 on success or nothing to replay, 2 on bad
    input, 1 on a SUMO failure or results that cannot be written."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for path in configs:
        try:
            out = replay_one(Path(path))
        except NothingToReplay as exc:
            print(f"{Path(path).stem}: {exc}")
            continue
        except (ConfigError, ProfileError, ReplayError, DataError) as exc:
            return fail(str(exc), 2)
        except SimulationError as exc:
            return fail(f"{path}: SUMO failed during replay: {exc}", 1)
        except WriteError as exc:
            return fail(f"{exc} (previous results of {Path(path).stem!r} left as they were)", 1)
        print(f"{Path(path).stem}: wrote {out}/replay.json, figures/{FIGURE_DIR}/, report.md")
    return 0
