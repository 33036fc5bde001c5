"""``learning_curves.png``: test rollout RMSE against minutes of own data, one panel per family.

Per method (its colour and line style, :func:`federated.report.styles.style`) the
median over the bucket's vehicles, drawn at the bucket's median minutes, with the
interquartile range as a band; log RMSE axis (:mod:`federated.report.learning_curves`).
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from federated.report.figures import png_bytes
from federated.report.learning_curves import curves
from federated.report.roles import methods_of
from federated.report.styles import style

FIGURE = "learning_curves.png"


def learning_curve_figure(metrics: dict) -> bytes | None:
    """The PNG bytes, or None for an experiment without a fleet."""
    per_family = curves(metrics)
    if not per_family:
        return None
    methods = methods_of(metrics)
    n = len(per_family)
    cols = min(n, 2)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6.0 * cols, 3.8 * rows), squeeze=False)
    fig.suptitle(f"{metrics['experiment']}: test rollout RMSE vs own training data (median, IQR band)")
    for ax, (family, per_method) in zip(axes.flat, per_family.items()):
        for method, points in per_method.items():
            if not points:
                continue
            color, ls = style(method, methods)
            x = [p.minutes for p in points]
            ax.plot(x, [p.median for p in points], color=color, ls=ls, marker="o", ms=3, lw=1.4, label=method)
            ax.fill_between(x, [p.q25 for p in points], [p.q75 for p in points], color=color, alpha=0.12, lw=0)
        count = max((p.count for pts in per_method.values() for p in pts), default=0)
        vehicles = sum(p.count for p in next(iter(per_method.values()), []))
        ax.set_title(f"{family} ({vehicles} vehicles, ≤ {count} a bucket)", fontsize=9)
        ax.set_yscale("log")
        ax.set_xlabel("own training data (min)")
        ax.set_ylabel("speed RMSE (m/s)")
        ax.grid(True, which="both", alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return png_bytes(fig)
