"""The calibrated Eq. 1-2 baseline of a ``[recorded]`` experiment: one class per car.

Each car is calibrated (:func:`sim.recorded.calibration.calibrate`) on its own training files only
and scored on each of its test files by open-loop rollouts, over whole segments and over
60 s windows started from the recorded state (the headline), with crash counts.
:func:`leave_one_file_out` chooses among fitting variants without touching test files:
each training file of a car is held out in turn, the car calibrated on the others and
scored on it. ``python -m studies.calibration_variants CONFIG`` runs both and writes
``results/<exp>/calibration.json``: the study that chose the variant ``make train`` uses
(:class:`Variant`'s defaults), not part of the pipeline.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from dataclasses import dataclass

import numpy as np

from sim.base.atomic import write_atomic
from sim.datasets.trace import Trace, as_trace
from sim.recorded.calibration import WINDOW, calibrate, score
from sim.base.cli import fail, run_main
from sim.config.experiment import ConfigError, ExperimentConfig, load_config
from sim.recorded.importer import RecordedImport, load_recorded, trajectories
from sim.datasets.recorder import results_dir
from sim.stability import class_stability



@dataclass(frozen=True)
class Variant:
    """How a car is fitted: with actuator lag or not, on whole segments (inf) or windows (s), gap weight.

    The default is what leave-one-training-file-out chose on exp3_openacc (median over
    cars, 60 s windows of the held-out file): lag, whole segments, w_gap 0.1 gave
    0.270 m/s / 2.07 m; without lag 0.326 / 2.31; fitting on 60 s windows 0.280 / 2.16
    (lag) and 0.315 / 2.35 (no lag); w_gap 0.3 / 0.03 0.290 / 0.277 m/s.
    """

    lag: bool = True
    fit_on: float = np.inf
    gap_weight: float = 0.1

    @property
    def name(self) -> str:
        fit = "segments" if not np.isfinite(self.fit_on) else f"windows{self.fit_on:g}"
        return f"{'lag' if self.lag else 'nolag'}-{fit}-w{self.gap_weight:g}"


def car_tracks(imp: RecordedImport, car: str, role: str, dt: float) -> dict[str, list[Trace]]:
    """stem → the car's segments in that file, as calibration tracks."""
    return {stem: [as_trace(c, step_length=dt) for c in segs] for stem, segs in trajectories(imp, car, role, dt).items()}


def _fit(tracks: list[Trace], dt: float, v: Variant, name: str, seed: int, starts: int):
    return calibrate(tracks, dt, name=name, lag=v.lag, fit_on=v.fit_on, gap_weight=v.gap_weight,
                     starts=starts, seed=seed)


def leave_one_file_out(imp: RecordedImport, dt: float, variants: list[Variant], seed: int = 0,
                       starts: int = 3) -> dict:
    """Per variant and car: speed/gap RMSE (60 s windows) on each held-out training file, and their medians."""
    out: dict = {}
    for v in variants:
        per_car = {}
        for car in imp.vehicles:
            files = car_tracks(imp, car, "train", dt)
            if len(files) < 2:
                continue
            folds = {}
            for held in files:
                rest = [t for stem, ts in files.items() if stem != held for t in ts]
                c = _fit(rest, dt, v, car, seed, starts)
                s = score(c.vehicle_class, files[held], dt, WINDOW)
                folds[held] = {"speed_rmse": s.speed_rmse, "gap_rmse": s.gap_rmse, "crashes": s.crashes}
            per_car[car] = {"folds": folds,
                            "speed_rmse": statistics.median(f["speed_rmse"] for f in folds.values()),
                            "gap_rmse": statistics.median(f["gap_rmse"] for f in folds.values())}
        out[v.name] = {"cars": per_car,
                       "median_speed_rmse": statistics.median(c["speed_rmse"] for c in per_car.values()),
                       "median_gap_rmse": statistics.median(c["gap_rmse"] for c in per_car.values())}
    return out


def calibrate_experiment(cfg: ExperimentConfig, variant: Variant = Variant(), imp: RecordedImport | None = None,
                         starts: int = 8) -> dict:
    """Per car: the fitted class, its analytic string stability, fit diagnostics and test scores."""
    imp = imp if imp is not None else load_recorded(cfg)
    dt = cfg.step_length
    cars = {}
    for car in imp.vehicles:
        train = [t for ts in car_tracks(imp, car, "train", dt).values() for t in ts]
        c = _fit(train, dt, variant, car, cfg.seed, starts)
        vc = c.vehicle_class
        stab = class_stability(vc)
        tests = {}
        for stem, ts in car_tracks(imp, car, "test", dt).items():
            tests[stem] = {"whole": score(vc, ts, dt).as_dict(), "windows": score(vc, ts, dt, WINDOW).as_dict()}
        cars[car] = {"fit": c.as_dict(), "test": tests,
                     "analytic": {"peak_gain": stab.peak_gain, "string_stable": stab.string_stable}}
    def med(kind: str, key: str) -> float | None:
        vals = [s[kind][key] for c in cars.values() for s in c["test"].values()]
        return statistics.median(vals) if vals else None

    per_car_median = {}
    for kind in ("whole", "windows"):
        for key in ("speed_rmse", "gap_rmse"):
            vals = []
            for c in cars.values():
                if c["test"]:
                    n = sum(s[kind]["samples"] for s in c["test"].values())
                    vals.append(float(np.sqrt(sum(s[kind][key] ** 2 * s[kind]["samples"] for s in c["test"].values()) / n)))
            per_car_median[f"{kind}_{key}"] = statistics.median(vals) if vals else None
    return {"experiment": cfg.name, "config_hash": cfg.config_hash, "variant": variant.name, "window": WINDOW,
            "cars": cars, "median_over_cars": per_car_median,
            "crashes": {kind: sum(s[kind]["crashes"] for c in cars.values() for s in c["test"].values())
                        for kind in ("whole", "windows")},
            "median_over_car_files": {f"{k}_{m}": med(k, m) for k in ("whole", "windows") for m in ("speed_rmse", "gap_rmse")}}


def _round(x):
    if isinstance(x, float):
        return float(f"{x:.6g}") if np.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _round(v) for k, v in sorted(x.items())}
    if isinstance(x, (list, tuple)):
        return [_round(v) for v in x]
    return x


def write_calibration(cfg: ExperimentConfig, report: dict) -> str:
    """Write ``results/<exp>/calibration.json`` (keys sorted, 6 significant digits); returns its path."""
    path = results_dir() / cfg.name / "calibration.json"
    write_atomic(path, json.dumps(_round(report), indent=2, sort_keys=True) + "\n")
    return str(path)


def cmd_calibrate(path: Path, lag: bool, fit_on: float, gap_weight: float, starts: int) -> int:
    """Calibrate Eq. 1-2 per car of a [recorded] experiment, print the table, write calibration.json."""
    try:
        cfg = load_config(path)
        if cfg.recorded is None:
            raise ConfigError(f"{path}: recorded: missing (calibrate needs an experiment on recorded data)")
        imp = load_recorded(cfg)
    except ConfigError as exc:
        return fail(str(exc), 2)
    report = calibrate_experiment(cfg, Variant(lag=lag, fit_on=fit_on, gap_weight=gap_weight), imp, starts=starts)
    print(f"{'car':16} {'k_s':>7} {'k_v':>7} {'tau':>6} {'delta':>6} {'tau_a':>6} {'peak':>6} "
          f"{'v whole':>8} {'g whole':>8} {'v 60s':>7} {'g 60s':>7} crashes")
    for car, c in report["cars"].items():
        f = c["fit"]
        test = c["test"].values()
        n = {k: sum(s[k]["samples"] for s in test) or 1 for k in ("whole", "windows")}
        rm = {(k, m): (sum(s[k][m] ** 2 * s[k]["samples"] for s in test) / n[k]) ** 0.5
              for k in ("whole", "windows") for m in ("speed_rmse", "gap_rmse")}
        crashes = sum(s["windows"]["crashes"] + s["whole"]["crashes"] for s in test)
        print(f"{car:16} {f['K'][0]:7.4f} {f['K'][1]:7.4f} {f['tau']:6.3f} {f['delta']:6.2f} {f['actuator_lag']:6.3f} "
              f"{c['analytic']['peak_gain']:6.3f} {rm['whole', 'speed_rmse']:8.3f} {rm['whole', 'gap_rmse']:8.2f} "
              f"{rm['windows', 'speed_rmse']:7.3f} {rm['windows', 'gap_rmse']:7.2f} {crashes}")
    print("median over cars:", {k: round(v, 3) for k, v in report["median_over_cars"].items() if v is not None})
    print(f"wrote {write_calibration(cfg, report)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m studies.calibration_variants CONFIG [--no-lag] [--fit-on S] [--gap-weight W] [--starts N]``."""
    parser = argparse.ArgumentParser(prog="python -m studies.calibration_variants",
                                     description="fit Eq. 1-2 per car of a [recorded] experiment, write calibration.json")
    parser.add_argument("config", type=Path)
    parser.add_argument("--no-lag", dest="lag", action="store_false", help="fit without the first-order actuator lag")
    parser.add_argument("--fit-on", type=float, default=float("inf"), help="window length (s) of the fitted rollouts")
    parser.add_argument("--gap-weight", type=float, default=0.1, help="weight (m/s per m) of gap errors in the fit")
    parser.add_argument("--starts", type=int, default=8)
    args = parser.parse_args(argv)
    return run_main(lambda: cmd_calibrate(args.config, args.lag, args.fit_on, args.gap_weight, args.starts))


if __name__ == "__main__":
    sys.exit(main())
