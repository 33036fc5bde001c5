"""Every sharing method against its local one, across experiments: a table and a heat map.

For each experiment and each method that shares something (pooled, a federated strategy,
a personalization), the ratio of its headline median speed RMSE (m/s, :func:`headline`) to
that of its local method (:meth:`ReportMethods.of` with :data:`Role.LOCAL`: the same family
with the same options, ``local`` for ``ifca``, ``local_mean`` for ``ifca_mean``,
``calibrated`` for ``federated_calibrated``). Below 1 the sharing helped, above 1 it hurt;
within the resolution of :mod:`federated.report.ties` the two tie, and the cell says so
whatever the ratio (on the noise-free experiments every good method reaches ~1e-4 m/s, where
a ratio of 0.5 is a difference of 5e-5 m/s: no win).

The figure is ``docs/figures/baselines.png`` (written by ``make docs`` beside
docs/results.md); the page's section is :func:`comparison_lines`.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.colors import TwoSlopeNorm  # noqa: E402

from federated.report.figures import png_bytes  # noqa: E402
from federated.report.roles import ReportMethods, Role  # noqa: E402
from federated.report.ties import tied  # noqa: E402

#: Where the results page links the figure, relative to docs/results.md.
FIGURE = "figures/baselines.png"


@dataclass(frozen=True)
class Cell:
    """One method on one experiment: its median speed RMSE, its local method's, their ratio, a tie or not."""

    method: str
    local: str
    rmse: float
    local_rmse: float

    @property
    def ratio(self) -> float:
        return self.rmse / self.local_rmse if self.local_rmse > 0 else math.inf

    @property
    def tie(self) -> bool:
        return tied(self.rmse, self.local_rmse)


@dataclass(frozen=True)
class Comparison:
    """``experiments`` (names, rows) × ``methods`` (columns, table order) → :class:`Cell` or absent."""

    experiments: tuple[str, ...]
    methods: tuple[str, ...]
    cells: dict[tuple[str, str], Cell]

    def cell(self, experiment: str, method: str) -> Cell | None:
        return self.cells.get((experiment, method))

    def wins(self, method: str) -> tuple[int, int, int]:
        """(experiments where ``method`` beats its local method, ties, loses)."""
        got = [c for (e, m), c in self.cells.items() if m == method]
        return (sum(1 for c in got if not c.tie and c.ratio < 1), sum(1 for c in got if c.tie),
                sum(1 for c in got if not c.tie and c.ratio > 1))


def comparison(runs: Sequence, headline: Callable[[dict], dict[str, float]]) -> Comparison:
    """The :class:`Comparison` of ``runs`` (:class:`~federated.report.results.ExperimentResults`), each method's
    headline median read by ``headline(metrics)``; a method without a local method trained beside it is left out."""
    names, cells, seen = [], {}, set()
    table = ReportMethods.of_pages(r.methods for r in runs)
    for run in runs:
        methods = run.methods
        med = headline(run.metrics)
        name = run.metrics.get("experiment", run.path.name)
        row = False
        for m, x in med.items():
            if methods.role(m) in (None, Role.LOCAL):
                continue
            local = methods.of(m, Role.LOCAL)
            if local is None or local not in med:
                continue
            cells[(name, m)] = Cell(m, local, x, med[local])
            seen.add(m)
            row = True
        if row:
            names.append(name)
    return Comparison(tuple(names), tuple(table.order(seen)), cells)


def heatmap_png(comp: Comparison) -> bytes:
    """The heat map, a row per method and a column per experiment: log ratio to the local method, blue below 1
    (sharing helped), red above; each cell's ratio printed, "tie" (white) within the resolution; grey where the
    method was not trained."""
    rows, cols = len(comp.methods), len(comp.experiments)
    values = np.full((rows, cols), np.nan)
    for i, m in enumerate(comp.methods):
        for j, e in enumerate(comp.experiments):
            c = comp.cell(e, m)
            if c is not None:
                values[i, j] = 0.0 if c.tie else max(-1.0, min(1.0, math.log10(c.ratio)))
    fig, ax = plt.subplots(figsize=(2.6 + 0.85 * cols, 1.6 + 0.28 * rows))
    cmap = plt.get_cmap("RdBu_r").with_extremes(bad="#dddddd")
    image = ax.imshow(np.ma.masked_invalid(values), cmap=cmap, norm=TwoSlopeNorm(vcenter=0.0, vmin=-1.0, vmax=1.0),
                      aspect="auto")
    for i, m in enumerate(comp.methods):
        for j, e in enumerate(comp.experiments):
            c = comp.cell(e, m)
            if c is not None:
                text = "tie" if c.tie else (f"{c.ratio:.2f}" if c.ratio < 10 else f"{c.ratio:.2g}")
                ax.text(j, i, text, ha="center", va="center", fontsize=6.5,
                        color="white" if abs(values[i, j]) > 0.6 else "black")
    ax.set_xticks(range(cols), comp.experiments, rotation=35, ha="right", fontsize=7)
    ax.set_yticks(range(rows), comp.methods, fontsize=7)
    bar = fig.colorbar(image, ax=ax, fraction=0.04, pad=0.02, ticks=[-1.0, -0.5, 0.0, 0.5, 1.0])
    bar.ax.set_yticklabels(["≤0.1", "0.32", "1", "3.2", "≥10"], fontsize=7)
    bar.set_label("median speed RMSE / its local method's", fontsize=7)
    ax.set_title("Sharing against each vehicle's own data (below 1: sharing helped)", fontsize=9)
    fig.tight_layout()
    return png_bytes(fig)


def comparison_lines(comp: Comparison, fmt: Callable[[float | None], str]) -> list[str]:
    """The results page's section: the figure, then a row per method: its ratio on each experiment, and over them
    its wins, ties and losses against its local method."""
    if not comp.cells:
        return []
    out = ["## Sharing against local, every experiment", "",
           "Each sharing method's median speed RMSE over its local method's (same family and options: `local` for "
           "`ifca`, `local_mean` for `ifca_mean`, `calibrated` for `federated_calibrated`); below 1 sharing helped, "
           "`tie`: the two within the resolution stated under the table above, whatever the ratio; —: not trained "
           "there.", "", f"![ratio to local]({FIGURE})", ""]
    head = ["method"] + [f"`{e}`" for e in comp.experiments] + ["beats local", "ties", "loses"]
    out += ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for m in comp.methods:
        cells = []
        for e in comp.experiments:
            c = comp.cell(e, m)
            cells.append("—" if c is None else ("tie" if c.tie else fmt(c.ratio)))
        out.append("| " + " | ".join([f"`{m}`"] + cells + [str(n) for n in comp.wins(m)]) + " |")
    return out
