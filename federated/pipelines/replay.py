"""``make replay``: closed-loop replay of every learned model (:mod:`federated.replay.closed_loop`),
its figures, replay.json and the rebuilt report.md."""
from __future__ import annotations

import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from sim.atomic import replace_folder, write_atomic
from sim.config import ConfigError, load_config
from sim.engine import SimulationError
from sim.profiles import ProfileError
from sim.recorder import results_dir

from federated.data import DataError
from federated.records import record_text
from federated.replay.closed_loop import ReplayError, ReplayOutcome, replay_experiment
from federated.replay.recorded import replay_recorded
from federated.report.document import write_report
from federated.report.replay_figures import FIGURE_DIR, render_replay_figures

log = logging.getLogger("federated.pipelines.replay")


def write_outputs(exp_dir: Path, outcome: ReplayOutcome) -> None:
    """Figures (the replay folder swapped in whole), replay.json, then report.md."""
    pngs = render_replay_figures(outcome.experiment, outcome.record["methods"], outcome.traces, outcome.runs,
                                 outcome.experiment.step_length)

    def fill(staging: Path) -> None:
        for name, png in pngs.items():
            write_atomic(staging / Path(name).relative_to(FIGURE_DIR), png)

    replace_folder(exp_dir / "figures" / FIGURE_DIR, fill)
    write_atomic(exp_dir / "replay.json", record_text(outcome.record))
    if (exp_dir / "metrics.json").is_file():
        write_report(exp_dir)
    else:
        log.warning("%s: no metrics.json, report.md not rebuilt", exp_dir)


def replay_one(config_path: Path, progress: bool = True) -> Path:
    exp = load_config(Path(config_path))
    if exp.recorded is not None:  # a [recorded] experiment: behind the recorded leaders
        outcome = replay_recorded(exp, progress=progress)
    else:
        outcome = replay_experiment(Path(config_path), progress=progress)
    exp_dir = results_dir() / outcome.record["experiment"]
    write_outputs(exp_dir, outcome)
    return exp_dir


def replay_main(configs: Sequence[Path]) -> int:
    """CLI entry (``python -m federated replay``): 0 on success, 2 on bad input, 1 on a SUMO failure."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for path in configs:
        try:
            out = replay_one(Path(path))
        except (ConfigError, ProfileError, ReplayError, DataError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except SimulationError as exc:
            print(f"error: {path}: SUMO failed during replay: {exc}", file=sys.stderr)
            return 1
        print(f"{Path(path).stem}: wrote {out}/replay.json, figures/{FIGURE_DIR}/, report.md")
    return 0
