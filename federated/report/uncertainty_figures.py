"""Uncertainty figures (PNG bytes), under ``figures/uncertainty/`` so the generic list skips them.

- ``reliability.png``: observed vs nominal coverage of the one-step predictive intervals,
  one line per method, pooled over the vehicles (point-weighted), one panel per test
  scenario. Above the diagonal: intervals too wide (under-confident); below: too narrow.
- ``reliability_recalibrated.png`` (records with ``one_step_recalibrated``, recorded
  experiments): the same for the predictive recalibrated on training-file folds.
- ``bands_<scenario>.png``: per vehicle (rows) and method (columns) the recorded speed and
  the model's band: the 5-95 % envelope of the sampled rollouts (dynamic preset, vehicles
  for which the scenario is held out) or the static prediction ± 2σ (paper preset); for a
  recorded experiment one panel per (car, test file), its first segment, the bands of its
  consecutive 60 s windows (each restarted from the recorded state) side by side.
"""
from __future__ import annotations

from functools import partial

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from federated.report.figures import MAX_VEHICLES, png_bytes
from federated.report.roles import ReportMethods, Role
from federated.report.styles import style

FOLDER = "uncertainty"
RECAL = "one_step_recalibrated"  # recorded experiments: federated.model.selection.recalibration
TICKS = partial(MaxNLocator, nbins=4)  # a few ticks a panel: each tick is a handful of artists to lay out
GRID_RC = {"axes.titley": 1.0, "xtick.labelsize": 7, "ytick.labelsize": 7}  # see band_figure


def _margins(fig, left: float, right: float, bottom: float, top: float, **space) -> None:
    """Fixed figure margins in inches (no tight_layout pass, which measures every label's extent)."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left / w, right=1.0 - right / w, bottom=bottom / h, top=1.0 - top / h, **space)


def pooled_reliability(per_vehicle: dict, scenario: str, key: str = "one_step") -> tuple[list[float], list[float]]:
    """(nominal levels, observed coverage) of one method on a scenario, point-weighted over vehicles."""
    rows = [r[scenario][key] for r in per_vehicle.values() if scenario in r and key in r[scenario]]
    if not rows:
        return [], []
    levels = sorted(rows[0]["reliability"], key=float)
    total = sum(r["points"] for r in rows)
    return ([float(p) for p in levels],
            [sum(r["reliability"][p] * r["points"] for r in rows) / total for p in levels])


def band_methods(methods: ReportMethods, bands) -> list[str]:
    """The band figures' columns, those with bands: the learned local methods, the first learned pooled one, the
    learned personalized ones (the comparisons of the uncertainty sections), then the baseline law."""
    learned = methods.learned_among(bands)
    shown = (methods.having(learned, Role.LOCAL) + methods.having(learned, Role.POOLED)[:1]
             + methods.having(learned, Role.PERSONALIZED))
    return shown + ([methods.baseline] if methods.baseline in bands and methods.baseline not in shown else [])


def reliability_figure(experiment: str, uncertainty: dict, key: str = "one_step",
                       methods: ReportMethods | None = None) -> bytes | None:
    """One panel a scored scenario (None when nothing was scored: ``test = []``); every method of ``uncertainty``
    in the table order and style of ``methods`` (default the registry's)."""
    methods = methods or ReportMethods()
    scenarios = sorted({s for per_v in uncertainty.values() for per_s in per_v.values() for s in per_s})
    if not scenarios:
        return None
    fig, axes = plt.subplots(1, len(scenarios), figsize=(4.2 * len(scenarios), 4.2), squeeze=False)
    what = "recalibrated one-step intervals (training-file folds)" if key == RECAL else "one-step intervals"
    fig.suptitle(f"{experiment}: reliability of the {what}")
    for ax, scenario in zip(axes[0], scenarios):
        ax.plot([0, 1], [0, 1], color="black", lw=0.8, ls=":", label="ideal (observed = nominal)")
        for m in methods.order(uncertainty):
            nominal, observed = pooled_reliability(uncertainty[m], scenario, key)
            color, ls = style(m, methods)
            ax.plot(nominal, observed, color=color, ls=ls, marker=".", lw=1.2, label=m)
        ax.set_title(scenario, fontsize=9)
        ax.set_xlabel("nominal coverage")
        ax.set_ylabel("observed coverage")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
    axes[0][0].legend(fontsize=7, loc="upper left")
    _margins(fig, left=0.7, right=0.2, bottom=0.6, top=0.75, wspace=0.3)
    return png_bytes(fig)


def _trace(data, band: tuple, vehicle: str, scenario: str) -> tuple:
    """(time, recorded speed, low, mid, high): a recorded band carries its own (time, speed), a
    simulated one (low, mid, high) is drawn over ``data.vehicles[vehicle].test[scenario]``."""
    if len(band) == 5:
        return band
    traj = data.vehicles[vehicle].test[scenario]
    return (traj.time, traj.speed, *band)


def band_figure(data, bands: dict, scenario: str, dynamic: bool, table: ReportMethods | None = None) -> bytes | None:
    table = table or ReportMethods()
    methods = band_methods(table, bands)
    vehicles = [v for v in data.vehicles if all(bands[m].get(v, {}).get(scenario) is not None for m in methods)][:MAX_VEHICLES]
    if not methods or not vehicles:
        return None
    # Fixed title heights and tick sizes set once (rc), not per axes: matplotlib's automatic title
    # position measured every axis's tick labels at draw, a third of a 6 x 6 grid's time.
    with plt.rc_context(GRID_RC):
        fig, axes = plt.subplots(len(vehicles), len(methods), figsize=(3.2 * len(methods), 2.4 * len(vehicles)),
                                 squeeze=False, sharex=True)
    kind = "5-95 % envelope of sampled rollouts" if dynamic else "prediction ± 2σ"
    fig.suptitle(f"{data.experiment}: {kind} on '{scenario}'")
    for i, v in enumerate(vehicles):
        for j, m in enumerate(methods):
            ax = axes[i][j]
            time, speed, low, mid, high = _trace(data, bands[m][v][scenario], v, scenario)
            color = style(m, table).colour
            ax.fill_between(time, low, high, color=color, alpha=0.3, lw=0)
            ax.plot(time, mid, color=color, lw=0.9)
            ax.plot(time, speed, color="black", lw=0.7)
            ax.set_title(f"{v}, {m}", fontsize=8)
            ax.yaxis.set_major_locator(TICKS())
            if j == 0:
                ax.set_ylabel("speed (m/s)", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)", fontsize=8)
    axes[0][0].xaxis.set_major_locator(TICKS())  # shared by every panel (sharex)
    # Fixed margins in inches, not tight_layout: on a 10 × 6 grid tight_layout measured every
    # label's extent and cost as much as drawing the figure (~1.7 s a figure, 3 a recorded run).
    _margins(fig, left=0.6, right=0.15, bottom=0.5, top=0.65, wspace=0.28, hspace=0.42)
    return png_bytes(fig)


def render_all(data, uncertainty: dict, bands: dict, dynamic: bool,
               methods: ReportMethods | None = None) -> dict[str, bytes]:
    """{``uncertainty/<name>.png``: PNG bytes}: the reliability diagram and a band figure per test
    scenario; none without test scenarios. ``methods``: the experiment's method table (default the registry's)."""
    reliability = reliability_figure(data.experiment, uncertainty, methods=methods)
    if reliability is None:
        return {}
    out = {f"{FOLDER}/reliability.png": reliability}
    if any(RECAL in r for per_v in uncertainty.values() for per_s in per_v.values() for r in per_s.values()):
        out[f"{FOLDER}/reliability_recalibrated.png"] = reliability_figure(data.experiment, uncertainty, RECAL, methods)
    for s in sorted({s for per_v in bands.values() for per_s in per_v.values() for s in per_s}):
        png = band_figure(data, bands, s, dynamic, methods)
        if png is not None:
            out[f"{FOLDER}/bands_{s}.png"] = png
    return out
