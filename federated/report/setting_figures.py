"""The transfer cases of the law per headway setting as a figure: ``settings/transfer.png``.

A transfer case is a car scored on a test file of a setting it never drove in training
(metrics.json ``setting_law``; exp3_openacc: AUDI_A4, MAZDA_3 and TESLA_MODELX on the long
setting). One row a case, the first segment of the file: the recorded gap (m) and speed (m/s)
in black, beside the whole-segment open-loop rollouts, from the recorded initial state, of the
car's calibrated law (it knows no setting), of the law per setting (the fleet's scale of the
desired distance), and of the GP on the calibrated law. In a subfolder, so the report's generic
figure list does not repeat it (the setting section links it).
"""
from __future__ import annotations

import numpy as np

from federated.report.figures import STYLE, png_bytes, plt

FIGURE = "settings/transfer.png"
METHODS = ("calibrated", "personalized_calibrated", "calibrated_setting")
COLOURS = {**{m: STYLE[m] for m in METHODS if m in STYLE}, "calibrated": ("tab:orange", "--"),
           "calibrated_setting": ("tab:purple", "-")}


def transfer_cases(record: dict) -> list[tuple[str, str, str, str]]:
    """(car, test file, setting, source of its law) for every test file of a known setting the car did not
    train on, cars and files in name order; ``record`` is metrics.json ``setting_law``."""
    out = []
    for car in sorted(record.get("cars", {})):
        cr = record["cars"][car]
        for stem, s in sorted(cr["test_files"].items()):
            if s != "unknown" and s not in cr["train_settings"]:
                out.append((car, stem, s, cr["law"].get(s, {}).get("source", "fallback")))
    return out


def transfer_figure(experiment: str, record: dict, traces: dict, dt: float) -> bytes | None:
    """PNG bytes of every transfer case (module docstring); None without one. ``traces``: method → car →
    test file → whole-segment rollouts (objects with ``track``, ``speed``, ``gap``), ``dt`` s."""
    cases = [c for c in transfer_cases(record) if any(c[1] in traces.get(m, {}).get(c[0], {}) for m in METHODS)]
    if not cases:
        return None
    fig, axes = plt.subplots(len(cases), 2, figsize=(11, 2.8 * len(cases)), squeeze=False)
    fig.suptitle(f"{experiment}: cars on a headway setting they never drove (open-loop rollouts)")
    for row, (car, stem, setting, source) in zip(axes, cases):
        runs = {m: traces[m][car][stem][0] for m in METHODS if stem in traces.get(m, {}).get(car, {})}
        track = next(iter(runs.values())).track
        t = np.arange(track.rows) * dt
        ax_g, ax_v = row
        ax_g.plot(t, track.gap, color="black", lw=1.8, label="recorded")
        ax_v.plot(t, track.leader_speed, color="grey", lw=0.8, label="leader (recorded)")
        ax_v.plot(t, track.speed, color="black", lw=1.8, label="recorded")
        for method, run in runs.items():
            color, ls = COLOURS.get(method, ("tab:gray", "-"))
            label = f"{method} ({source} {setting})" if method == "calibrated_setting" else method
            ax_g.plot(t, run.gap, color=color, ls=ls, lw=1.1, label=label)
            ax_v.plot(t, run.speed, color=color, ls=ls, lw=1.1)
        ax_g.set_title(f"{car} on {stem} ({setting}; trained without it)", fontsize=9)
        ax_g.set_ylabel("gap (m)")
        ax_v.set_ylabel("speed (m/s)")
    for ax in axes[-1]:
        ax.set_xlabel("time (s) from the segment start")
    axes[0][0].legend(fontsize=7, loc="upper left")
    axes[0][1].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return png_bytes(fig)
