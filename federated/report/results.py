"""One experiment's results folder, as the report reads it: metrics.json, replay.json, figures."""
from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

from federated.report.roles import ReportMethods


class ExperimentResults:
    """``results/<exp>/``; each file is read once, on first use."""

    def __init__(self, path: Path):
        self.path = Path(path)

    @cached_property
    def metrics(self) -> dict:
        """metrics.json (written by ``make train``; a report needs it)."""
        return json.loads((self.path / "metrics.json").read_text())

    @cached_property
    def methods(self) -> ReportMethods:
        """The experiment's method table and roles (:meth:`ReportMethods.of_metrics`; the registry's before
        metrics.json exists)."""
        return ReportMethods.of_metrics(self.metrics if (self.path / "metrics.json").is_file() else {})

    @cached_property
    def replay(self) -> dict | None:
        """replay.json, or None before ``make replay``."""
        path = self.path / "replay.json"
        return json.loads(path.read_text()) if path.is_file() else None

    @property
    def from_network(self) -> bool:
        """Whether the datasets are AVs logged in a SUMO network, not recorded cars (metrics.json
        ``data.source``; a report is rendered from the folder's own files)."""
        return (self.metrics.get("data") or {}).get("source") == "network"

    @cached_property
    def vtypes(self) -> dict | None:
        """vtypes.json (``python -m sim export-vtypes``), or None when the cars were not exported."""
        path = self.path / "vtypes.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def figures(self, subfolder: str = "") -> list[Path]:
        """The PNGs directly in ``figures/<subfolder>``, sorted by name."""
        folder = self.path / "figures" / subfolder
        return sorted(folder.glob("*.png")) if folder.is_dir() else []

    def figure(self, name: str) -> Path | None:
        """``figures/<name>`` if it exists."""
        path = self.path / "figures" / name
        return path if path.is_file() else None
