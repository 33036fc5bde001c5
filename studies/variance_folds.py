"""Choosing a physics-mean GP's predictive variance (``[model] residual_variance``) on training folds.

The two variances of :meth:`federated.model.kinds.gp_driver.GPDriverModel.predict_dist`,
"scaled" (c_r²·var r + σ_u²) and "epistemic" (var r + σ_u²), are scored one step ahead on
the folds of :func:`federated.model.folds.training_folds` (one held-out training file a
fold; a car with one file, its halves): per fold the model is conditioned on the other
folds (:func:`federated.model.selection.recalibration.fold_model`: θ, the law and c_r kept), so the
held-out file's inputs are partly outside the conditioning set, the situation var r(z) is
for. A car's folds are pooled: NLPD (nats/point, m/s²), 95 % coverage and width.

The rule (:func:`decide`, stated before any number was seen): "epistemic" only if its
median fold NLPD over cars is lower than "scaled"'s for ``personalized`` and not higher
for ``local``; otherwise "scaled". Test files are never read (only
``VehicleData.segments("train")``, through ``folds``).

``python -m studies.variance_folds CONFIG`` prints the table and the decision for the trained
models of ``CONFIG`` (``results/<exp>/models``, the config's model_hash). A one-off study that
chose the shipped default, not part of ``make train``.
"""
from __future__ import annotations

import statistics

import numpy as np

from federated.model.driver_model import load_model
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.kinds.physics_mean import RESIDUAL_VARIANCES
from federated.model.selection.recalibration import fold_model
from federated.model.folds import training_folds
from federated.model.gp.training import single_threaded
from federated.model.evaluation.uncertainty import gaussian_scores, one_step

from studies.trained import study_main

RULE_METHOD, GUARD_METHOD = "personalized", "local"


def fold_scores(model: GPDriverModel, vehicle, modes=RESIDUAL_VARIANCES) -> dict[str, dict]:
    """mode → pooled fold one-step scores {"points", "nlpd", "coverage_95", "width_95"} of ``model``."""
    parts: dict[str, list] = {m: [] for m in modes}
    for _, train, held in training_folds(vehicle):
        fm = fold_model(model, train)
        for mode in modes:
            fm.residual_variance = mode  # the same conditioning set and predictor for every mode
            parts[mode].extend(one_step(fm, t) for t in held)
    out = {}
    for mode, got in parts.items():
        mean, var, y = (np.concatenate([p[i] for p in got]) for i in range(3))
        s = gaussian_scores(mean, var, y)
        out[mode] = {k: s[k] for k in ("points", "nlpd", "coverage_95", "width_95")}
    return out


@single_threaded()
def variance_table(models: dict, vehicles: dict, modes=RESIDUAL_VARIANCES) -> dict:
    """{method: {car: {mode: fold scores}}} for every method whose models are all physics-mean GPs."""
    out = {}
    for method, per_car in models.items():
        if not per_car or not all(m.kind == "gp_physics" for m in per_car.values()):
            continue
        out[method] = {car: fold_scores(m, vehicles[car], modes) for car, m in sorted(per_car.items())}
    return out


def medians(table: dict) -> dict:
    """{method: {mode: median fold NLPD over cars}}."""
    return {method: {mode: statistics.median(row[mode]["nlpd"] for row in per_car.values())
                     for mode in next(iter(per_car.values()))}
            for method, per_car in table.items()}


def decide(table: dict, method: str = RULE_METHOD, guard: str = GUARD_METHOD) -> str:
    """The rule of the module docstring: "epistemic" or "scaled"."""
    med = medians(table)
    better = med[method]["epistemic"] < med[method]["scaled"]
    not_worse = guard not in med or med[guard]["epistemic"] <= med[guard]["scaled"]
    return "epistemic" if better and not_worse else "scaled"


def format_table(table: dict) -> str:
    """The fold table as text: per method and car, fold NLPD and 95 % coverage of each mode, then the medians."""
    lines = []
    for method, per_car in table.items():
        lines.append(f"{method}: car | fold NLPD scaled / epistemic | fold cov95 scaled / epistemic | points")
        for car, row in per_car.items():
            s, e = row["scaled"], row["epistemic"]
            lines.append(f"  {car:16s} {s['nlpd']:+.3f} / {e['nlpd']:+.3f} | {s['coverage_95']:.3f} / "
                         f"{e['coverage_95']:.3f} | {s['points']}")
        m = medians({method: per_car})[method]
        inband = {mode: sum(0.90 <= r[mode]["coverage_95"] <= 0.98 for r in per_car.values()) for mode in m}
        lines.append(f"  median NLPD {m['scaled']:+.3f} / {m['epistemic']:+.3f}; cars cov95 in [0.90, 0.98] "
                     f"{inband['scaled']} / {inband['epistemic']} of {len(per_car)}")
    lines.append(f"decision ({RULE_METHOD} lower median, {GUARD_METHOD} not higher): {decide(table)}")
    return "\n".join(lines)


def trained_models(setup, methods=None) -> dict:
    """{method: {car: GPDriverModel with a law prior}} from ``results/<exp>/models`` (files checked against the config's model_hash)."""
    out = {}
    root = setup.out_dir / "models"
    for mdir in sorted(p for p in root.iterdir() if p.is_dir()):
        if methods is not None and mdir.name not in methods:
            continue
        got = {p.stem: load_model(p, {"method": mdir.name, "model_hash": setup.model_hash})
               for p in sorted(mdir.glob("*.pt"))}
        if got and all(m.kind == "gp_physics" for m in got.values()):
            out[mdir.name] = got
    return out


def run(setup, data) -> None:
    """Print the fold table of the trained experiment."""
    print(format_table(variance_table(trained_models(setup), data.vehicles)))


def main(argv: list[str] | None = None) -> int:
    return study_main("variance_folds", run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
