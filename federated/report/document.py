"""results/<exp>/report.md, assembled from an explicit list of sections.

A section is a function of the results folder, ``(results: ExperimentResults) -> str |
None`` (markdown, or None to skip); it reads what it needs from the folder's files
(metrics.json, replay.json, figures/). :data:`SECTIONS` is the report, in order;
:func:`render_report` takes another list where a caller wants one.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from sim.base.atomic import write_atomic

from federated.report import (bounds_sections, cluster_sections, fleet_law_sections, fleet_sections, novelty_sections,
                             privacy_sections, recorded_sections, replay_recorded_sections, replay_sections, setting_sections,
                             train_sections, uncertainty_sections)
from federated.report.results import ExperimentResults

Section = Callable[[ExperimentResults], "str | None"]

#: The sections of report.md, in order. The replay's return None until replay.json exists.
SECTIONS: tuple[Section, ...] = (
    train_sections.section_header,
    train_sections.section_rmse,
    recorded_sections.section_recorded_scores,
    recorded_sections.section_recorded_targets,
    recorded_sections.section_calibrated,
    bounds_sections.section_calibration_bounds,
    recorded_sections.section_residual_scale,
    fleet_law_sections.section_fleet_law,
    setting_sections.section_settings,
    train_sections.section_paper,
    train_sections.section_targets,
    train_sections.section_findings,
    fleet_sections.section_learning_curves,
    train_sections.section_rounds,
    cluster_sections.section_clusters,
    uncertainty_sections.section_uncertainty,
    uncertainty_sections.section_uncertainty_targets,
    uncertainty_sections.section_uncertainty_sharing,
    novelty_sections.section_novelty,
    privacy_sections.section_privacy,
    fleet_sections.section_replay_sample,
    replay_sections.section_replay,
    replay_sections.section_stability,
    replay_recorded_sections.section_recorded_replay,
    replay_recorded_sections.section_network_replay,
    replay_recorded_sections.section_recorded_stability,
    train_sections.section_figures,
)


def render_report(exp_dir: Path, sections: Sequence[Section] = SECTIONS) -> str:
    """The markdown of report.md from the files in ``exp_dir`` (needs metrics.json)."""
    results = ExperimentResults(Path(exp_dir))
    parts = [text for section in sections if (text := section(results))]
    return "\n\n".join(parts) + "\n"


def write_report(exp_dir: Path, sections: Sequence[Section] = SECTIONS) -> Path:
    """Render report.md from the files in ``exp_dir`` and write it atomically."""
    path = Path(exp_dir) / "report.md"
    write_atomic(path, render_report(exp_dir, sections))
    return path
