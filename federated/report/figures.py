"""Figures of a trained experiment (the paper's Figs. 3, 5, 6/7), rendered to PNG bytes.

- ``training_data.png``: each vehicle's training scenarios, leader and AV speed (Fig. 3).
- ``knowledge_sharing_<scenario>.png``: per vehicle, truth vs the local and the federated
  methods' predictions on a test scenario (Fig. 5).
- ``personalization_<scenario>.png``: per vehicle, truth vs the pooled and the personalized
  methods' predictions (Figs. 6 and 7).

Which methods each figure draws is their role (:func:`figure_methods`), how each is drawn its
style (:mod:`federated.report.styles`).
"""
from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from federated.report.roles import ReportMethods, Role  # noqa: E402
from federated.report.styles import baseline_drawn_wide, style  # noqa: E402

#: The prediction figures: file stem, the roles they draw, title
PREDICTION_FIGURES = (("knowledge_sharing", (Role.LOCAL, Role.FEDERATED), "before/after knowledge sharing"),
                      ("personalization", (Role.POOLED, Role.PERSONALIZED), "pooled vs personalized"))


def png_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _grid(n: int, title: str):
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.6 * n), squeeze=False, sharex=False)
    fig.suptitle(title)
    return fig, axes[:, 0]


#: Vehicles drawn in the per-vehicle figures (a fleet shows its first few; its learning curves are
#: in ``learning_curves.png``, federated.report.fleet_figures).
MAX_VEHICLES = 6


def training_figure(data) -> bytes:
    vehicles = list(data.vehicles)[:MAX_VEHICLES]
    fig, axes = _grid(len(vehicles), f"{data.experiment}: training scenarios")
    for ax, v in zip(axes, vehicles):
        offset = 0.0
        for scenario, traj in sorted(data.vehicles[v].train.items()):
            t = traj.time + offset
            ax.plot(t, traj.leader_speed, color="black", lw=1, label="leader" if offset == 0 else None)
            ax.plot(t, traj.speed, color="tab:red", lw=1.2, label=f"{v} ({data.vehicles[v].class_name})" if offset == 0 else None)
            ax.text(t[0], traj.leader_speed.max(), scenario, fontsize=7, va="bottom")
            offset = t[-1] + traj.step_length
        ax.set_ylabel("speed (m/s)")
        ax.legend(fontsize=7, loc="lower left")
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return png_bytes(fig)


def figure_methods(methods: ReportMethods, present) -> dict[str, list[str]]:
    """{file stem: the methods of ``present`` its prediction figures draw, in table order}."""
    names = methods.order(present)
    return {stem: [m for m in names if methods.role(m) in roles] for stem, roles, _ in PREDICTION_FIGURES}


def prediction_figure(data, traces: dict, scenario: str, methods: list[str], title: str,
                      table: ReportMethods | None = None) -> bytes | None:
    table = table or ReportMethods()
    shown = [m for m in methods if m in traces]
    vehicles = [v for v in data.vehicles if scenario in data.vehicles[v].test][:MAX_VEHICLES]
    if not shown or not vehicles:
        return None
    fig, axes = _grid(len(vehicles), f"{data.experiment}: {title} on '{scenario}'")
    for ax, v in zip(axes, vehicles):
        traj = data.vehicles[v].test[scenario]
        ax.plot(traj.time, traj.leader_speed, color="black", lw=0.8, alpha=0.5, label="leader")
        ax.plot(traj.time, traj.speed, color="black", lw=1.6, label=f"{v} truth")
        for m in shown:
            color, ls = style(m, table)
            base = baseline_drawn_wide(m, table)
            ax.plot(traj.time, traces[m][v][scenario], color=color, ls=ls, lw=2.6 if base else 1.2,
                    alpha=0.6 if base else 1.0, label=m)
        ax.set_ylabel("speed (m/s)")
        ax.legend(fontsize=7, ncol=3, loc="lower left")
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return png_bytes(fig)


def render_all(setup, data, traces: dict) -> dict[str, bytes]:
    """Every figure of an experiment as {file name: PNG bytes} (nothing written yet)."""
    out = {"training_data.png": training_figure(data)}
    table = ReportMethods.of_setup(setup)
    drawn = figure_methods(table, traces)
    scenarios = sorted({s for vd in data.vehicles.values() for s in vd.test})
    for s in scenarios:
        for stem, _, title in PREDICTION_FIGURES:
            png = prediction_figure(data, traces, s, drawn[stem], title, table)
            if png is not None:
                out[f"{stem}_{s}.png"] = png
    return out


