"""Figures of a recorded experiment: a car's recorded vs rollout speed and gap, per method, on a test file.

``recorded/<car>__<stem>.png``: the first segment of the file, two panels (speed m/s, gap
m), the recorded follower in black, each method's whole-segment open-loop rollout from the
recorded initial state in its colour. In a subfolder, so the report's generic figure list
does not repeat them (the recorded sections link them).
"""
from __future__ import annotations

import numpy as np

from federated.report.figures import STYLE, png_bytes, plt

EXTRA_STYLE = {"calibrated": ("black", "--")}


def rollout_figure(car: str, stem: str, dt: float, traces: dict[str, list]) -> bytes:
    """``traces``: method → the whole-segment rollouts (objects with ``track``, ``speed``, ``gap``)."""
    fig, (ax_v, ax_g) = plt.subplots(2, 1, figsize=(9, 5.6), sharex=True)
    first = next(iter(traces.values()))[0].track
    t = np.arange(first.rows) * dt
    ax_v.plot(t, first.leader_speed, color="grey", lw=0.8, label="leader (recorded)")
    ax_v.plot(t, first.speed, color="black", lw=1.8, label=f"{car} (recorded)")
    ax_g.plot(t, first.gap, color="black", lw=1.8, label="recorded")
    for method, runs in traces.items():
        color, ls = {**STYLE, **EXTRA_STYLE}.get(method, ("tab:gray", "-"))
        color = "tab:orange" if method == "calibrated" else color
        ax_v.plot(t, runs[0].speed, color=color, ls=ls, lw=1.1, label=method)
        ax_g.plot(t, runs[0].gap, color=color, ls=ls, lw=1.1)
    ax_v.set_ylabel("speed (m/s)")
    ax_g.set_ylabel("gap (m)")
    ax_g.set_xlabel("time (s) from the segment start")
    ax_v.legend(fontsize=7, ncol=3, loc="lower left")
    fig.suptitle(f"{car} on {stem}: open-loop rollouts along the recorded leader")
    fig.tight_layout()
    return png_bytes(fig)


def render_all(data, traces: dict) -> dict[str, bytes]:
    """{``recorded/<car>__<stem>.png``: PNG bytes} for every car and test file (nothing written)."""
    out = {}
    for car, vd in data.vehicles.items():
        for stem in sorted(vd.segments("test")):
            per_method = {m: traces[m][car][stem] for m in traces if stem in traces[m].get(car, {})}
            if per_method:
                out[f"recorded/{car}__{stem}.png"] = rollout_figure(car, stem, data.step_length, per_method)
    return out
