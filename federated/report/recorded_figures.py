"""Figures of a recorded experiment: a car's recorded vs rollout speed and gap, per method, on a test file.

``recorded/<car>__<stem>.png``: the first segment of the file, two panels (speed m/s, gap
m), the recorded follower in black, each method's whole-segment open-loop rollout from the
recorded initial state in its style (:func:`rollout_style`). In a subfolder, so the report's generic figure list
does not repeat them (the recorded sections link them).
"""
from __future__ import annotations

import numpy as np

from federated.report.figures import png_bytes, plt
from federated.report.roles import ReportMethods
from federated.report.styles import Style, style


def rollout_style(method: str, methods: ReportMethods) -> Style:
    """The style of a method's rollout: its :func:`~federated.report.styles.style`, the baseline law's dashed (the
    learned models' rollouts start from it and often lie on it)."""
    got = style(method, methods)
    return Style(got.colour, "--") if method == methods.baseline else got


def draw_rollouts(ax_v, ax_g, car: str, dt: float, runs: dict, methods: ReportMethods | None = None,
                  labels: dict[str, str] | None = None) -> None:
    """Speed (``ax_v``, m/s) and gap (``ax_g``, m) of one recorded segment, the recorded follower in black,
    and each method's rollout of it. ``runs``: method → rollout (``track``, ``speed``, ``gap``), all of one
    track; ``methods``: the experiment's method table (default :meth:`ReportMethods.recorded`); ``labels``: legend
    text by method (default its name)."""
    methods = methods or ReportMethods.recorded()
    track = next(iter(runs.values())).track
    t = np.arange(track.rows) * dt
    ax_v.plot(t, track.leader_speed, color="grey", lw=0.8, label="leader (recorded)")
    ax_v.plot(t, track.speed, color="black", lw=1.8, label=f"{car} (recorded)")
    ax_g.plot(t, track.gap, color="black", lw=1.8, label="recorded")
    for method, run in runs.items():
        color, ls = rollout_style(method, methods)
        ax_v.plot(t, run.speed, color=color, ls=ls, lw=1.1, label=(labels or {}).get(method, method))
        ax_g.plot(t, run.gap, color=color, ls=ls, lw=1.1)
    ax_v.set_ylabel("speed (m/s)")
    ax_g.set_ylabel("gap (m)")


def rollout_figure(car: str, stem: str, dt: float, traces: dict[str, list],
                   methods: ReportMethods | None = None) -> bytes:
    """``traces``: method → the whole-segment rollouts (objects with ``track``, ``speed``, ``gap``)."""
    fig, (ax_v, ax_g) = plt.subplots(2, 1, figsize=(9, 5.6), sharex=True)
    draw_rollouts(ax_v, ax_g, car, dt, {m: runs[0] for m, runs in traces.items()}, methods)
    ax_g.set_xlabel("time (s) from the segment start")
    ax_v.legend(fontsize=7, ncol=3, loc="lower left")
    fig.suptitle(f"{car} on {stem}: open-loop rollouts along the recorded leader")
    fig.tight_layout()
    return png_bytes(fig)


def render_all(data, traces: dict, methods: ReportMethods | None = None) -> dict[str, bytes]:
    """{``recorded/<car>__<stem>.png``: PNG bytes} for every car and test file (nothing written); ``methods``: the
    experiment's method table."""
    out = {}
    for car, vd in data.vehicles.items():
        for stem in sorted(vd.segments("test")):
            per_method = {m: traces[m][car][stem] for m in traces if stem in traces[m].get(car, {})}
            if per_method:
                out[f"recorded/{car}__{stem}.png"] = rollout_figure(car, stem, data.step_length, per_method, methods)
    return out
