"""The transfer cases of the law per headway setting as a figure: ``settings/transfer.png``.

A transfer case is a car scored on a test file of a setting it never drove in training
(metrics.json ``setting_law``; exp3_openacc: AUDI_A4, MAZDA_3 and TESLA_MODELX on the long
setting). One row a case, the first segment of the file, drawn as the rollout figures are
(:func:`federated.report.recorded_figures.draw_rollouts`): the recorded speed (m/s) and gap (m)
in black beside the whole-segment open-loop rollouts, from the recorded initial state, of the
car's calibrated law (it knows no setting), of the law per setting (the fleet's scale of the
desired distance), of the fleet law personalized to the car, and of the personalized GP on the
law per setting (``personalized_setting``). In a subfolder, so the report's generic
figure list does not repeat it (the setting section links it).
"""
from __future__ import annotations

from federated.report.figures import png_bytes, plt
from federated.report.recorded_figures import draw_rollouts
from federated.report.roles import ReportMethods, Role

FIGURE = "settings/transfer.png"


def figure_methods(methods: ReportMethods) -> list[str]:
    """The methods drawn, in this order: the baseline law, the personalized methods of its family, then the
    methods that know the setting (:attr:`ReportMethods.setting_methods`)."""
    base = methods.baseline
    own = [m for m in methods.family_methods(base, methods.specs) if methods.role(m) is Role.PERSONALIZED
           and m not in methods.setting_methods]
    return [base] + own + list(methods.setting_methods)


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


def transfer_figure(experiment: str, record: dict, traces: dict, dt: float,
                    methods: ReportMethods | None = None) -> bytes | None:
    """PNG bytes of every transfer case (module docstring); None without one. ``traces``: method → car →
    test file → whole-segment rollouts (objects with ``track``, ``speed``, ``gap``), ``dt`` s; ``methods`` the
    experiment's method table (default :meth:`ReportMethods.recorded`)."""
    methods = methods or ReportMethods.recorded()
    shown = figure_methods(methods)
    law = methods.setting_methods[0]
    cases = [c for c in transfer_cases(record) if any(c[1] in traces.get(m, {}).get(c[0], {}) for m in shown)]
    if not cases:
        return None
    fig, axes = plt.subplots(len(cases), 2, figsize=(11, 2.8 * len(cases)), squeeze=False)
    fig.suptitle(f"{experiment}: cars on a headway setting they never drove (open-loop rollouts)")
    for (ax_v, ax_g), (car, stem, setting, source) in zip(axes, cases):
        runs = {m: traces[m][car][stem][0] for m in shown if stem in traces.get(m, {}).get(car, {})}
        draw_rollouts(ax_v, ax_g, car, dt, runs, methods, labels={law: f"{law} ({source} {setting})"})
        ax_v.set_title(f"{car} on {stem} ({setting}; trained without it)", fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("time (s) from the segment start")
    axes[0][0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return png_bytes(fig)


def render_all(experiment: str, record: dict, traces: dict, dt: float,
               methods: ReportMethods | None = None) -> dict[str, bytes]:
    """{:data:`FIGURE`: PNG bytes} when ``record`` (metrics.json's record) holds a ``setting_law`` with a
    transfer case that was rolled out; else {}."""
    png = transfer_figure(experiment, record["setting_law"], traces, dt, methods) if "setting_law" in record else None
    return {} if png is None else {FIGURE: png}
