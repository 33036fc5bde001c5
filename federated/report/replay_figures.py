"""Figures of a replay: per vehicle and test scenario, speed and gap of every learned model vs the true
controller (simulated experiments) or vs the recorded car (``[recorded]`` experiments), each method in its
style (:func:`federated.report.styles.style`)."""
from __future__ import annotations

import io

import numpy as np

from sim.config.experiment import ExperimentConfig

from federated.report.roles import ReportMethods
from federated.report.styles import style

FIGURE_DIR = "replay"  # results/<exp>/figures/replay/<vehicle>__<scenario>.png


def figure_name(vehicle: str, scenario: str) -> str:
    return f"{FIGURE_DIR}/{vehicle}__{scenario}.png"


def render_replay_figures(exp: ExperimentConfig, methods, traces: dict, replay: dict, dt: float,
                          table: ReportMethods | None = None) -> dict[str, bytes]:
    """Per vehicle and test scenario: speed and gap, learned (every method in ``methods``) vs true.

    ``traces`` and ``replay`` (the unrounded runs) as in ``federated.replay.closed_loop.ReplayOutcome``;
    ``table``: the experiment's method table (default the registry's); returns
    {``replay/<vehicle>__<scenario>.png``: PNG bytes}.

    A collided run is marked with an x at its first collision and "(collided)" in the
    legend; the gap axis is cut at twice the true run's largest gap so that a wreck the
    leader drives away from does not flatten the rest.
    """
    table = table or ReportMethods()
    if exp.segment_data:
        return render_recorded_figures(exp, methods, traces, dt, table)
    plt = _pyplot()
    out: dict[str, bytes] = {}
    for vehicle, per_scenario in traces.items():
        for scenario, trace in per_scenario.items():
            t = np.arange(trace["leader"]["speed"].size) * dt
            fig, (ax_v, ax_g) = plt.subplots(2, 1, figsize=(8, 5.6), sharex=True)
            fig.suptitle(f"{exp.name}: {vehicle} ({exp.vehicle_class(vehicle).name}) replayed on {scenario}")
            ax_v.plot(t, trace["leader"]["speed"], color="0.6", ls="--", lw=1, label="leader")
            for ax, key in ((ax_v, "speed"), (ax_g, "gap")):
                ax.plot(t, trace["true"][key], color="black", lw=3.5, alpha=0.35, label="true controller")
                for method in methods:
                    if method not in trace:
                        continue
                    hit = replay[method][vehicle][scenario].get("first_collision")
                    label = method if hit is None else f"{method} (collided)"
                    colour, ls = style(method, table)
                    ax.plot(t, trace[method][key], color=colour, lw=1.2, ls=ls, label=label)
                    if hit is not None and key == "gap":
                        ax.plot([hit], [0.0], marker="x", ms=8, color=colour)
            ax_v.set_ylabel("speed (m/s)")
            ax_g.set_ylabel("gap (m)")
            ax_g.axhline(0.0, color="tab:red", lw=0.8, ls=":")
            lowest = min(float(np.min(trace[m]["gap"])) for m in trace if m != "leader")
            ax_g.set_ylim(min(-2.0, lowest), 2.0 * float(np.max(trace["true"]["gap"])))
            ax_g.set_xlabel("time (s)")
            ax_v.legend(fontsize=7, ncol=3, loc="best")
            out[figure_name(vehicle, scenario)] = png_bytes(plt, fig)
    return out


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def png_bytes(plt, fig) -> bytes:
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def render_recorded_figures(exp: ExperimentConfig, methods, traces: dict, dt: float,
                            table: ReportMethods | None = None) -> dict[str, bytes]:
    """Per car and test file of a ``[recorded]`` experiment: recorded vs replayed speed and gap, every method.

    ``traces``: {car: {stem: {"segments": [{"start", "leader", "speed", "gap"}], "methods":
    {method: [{"speed", "gap", "first_collision"} per segment]}}}} (``federated.replay.recorded``);
    time is s into the recorded file (each segment from its ``start``). The whole-segment
    runs are drawn (the closed loop left alone for the whole segment); an x marks a collision.
    """
    plt = _pyplot()
    table = table or ReportMethods.recorded()
    out: dict[str, bytes] = {}
    for car, per_file in traces.items():
        for stem, trace in per_file.items():
            fig, (ax_v, ax_g) = plt.subplots(2, 1, figsize=(9, 5.6), sharex=True)
            fig.suptitle(f"{exp.name}: {car} on {stem}, recorded vs replayed in SUMO behind the recorded leader",
                         fontsize=10)
            for j, seg in enumerate(trace["segments"]):
                t = seg["start"] + np.arange(seg["speed"].size) * dt
                first = j == 0
                ax_v.plot(t, seg["leader"], color="0.6", ls="--", lw=1, label="recorded leader" if first else None)
                for ax, key in ((ax_v, "speed"), (ax_g, "gap")):
                    ax.plot(t, seg[key], color="black", lw=3.5, alpha=0.35, label="recorded car" if first else None)
                for method in methods:
                    runs = trace["methods"].get(method)
                    if runs is None:
                        continue
                    run = runs[j]
                    hit = run["first_collision"]
                    label = (method if hit is None else f"{method} (collided)") if first else None
                    colour, ls = style(method, table)
                    line = {"color": colour, "lw": 1.1, "ls": ls}
                    ax_v.plot(t, run["speed"], label=label, **line)
                    ax_g.plot(t, run["gap"], **line)
                    if hit is not None:
                        ax_g.plot([seg["start"] + hit], [0.0], marker="x", ms=8, color=colour)
            recorded_gap = max(float(np.max(s["gap"])) for s in trace["segments"])
            lowest = min([float(np.min(s["gap"])) for s in trace["segments"]]
                         + [float(np.min(r["gap"])) for rs in trace["methods"].values() for r in rs])
            ax_g.set_ylim(min(-2.0, lowest), 2.0 * recorded_gap)
            ax_g.axhline(0.0, color="tab:red", lw=0.8, ls=":")
            ax_v.set_ylabel("speed (m/s)")
            ax_g.set_ylabel("gap (m)")
            ax_g.set_xlabel("time in the recorded file (s)")
            ax_v.legend(fontsize=7, ncol=4, loc="best")
            out[figure_name(car, stem)] = png_bytes(plt, fig)
    return out
