"""Fleet learning curves and their targets, from a metrics.json record (no training needed)."""
from __future__ import annotations

import math

import pytest

from federated.report.fleet_figures import learning_curve_figure
from federated.report.learning_curves import BUCKETS, bucket_label, curves, targets


def record(scores: dict[str, dict[str, float]], minutes: dict[str, float], family: dict[str, str]) -> dict:
    """A metrics.json-shaped dict: ``scores[method][vehicle]`` on one test scenario."""
    return {"experiment": "fleetx", "settings": {"step_length": 0.1},
            "num_examples": {v: round(m * 600) for v, m in minutes.items()},
            "rmse": {m: {v: {"wave": s} for v, s in per.items()} for m, per in scores.items()},
            "fleet": {"families": {f: {"model": "linear_acc"} for f in set(family.values())}, "vehicle_family": family}}


def test_buckets_median_and_quartiles():
    minutes = {"a0": 1.0, "a1": 1.5, "a2": 1.9, "a3": 9.0, "b0": 5.0}
    family = {"a0": "fa", "a1": "fa", "a2": "fa", "a3": "fa", "b0": "fb"}
    local = {"a0": 1.0, "a1": 2.0, "a2": 4.0, "a3": 0.5, "b0": 3.0}
    rec = record({"local": local}, minutes, family)
    c = curves(rec)
    assert sorted(c) == ["fa", "fb"]
    first, last = c["fa"]["local"]
    assert (first.bucket, first.count, first.median, first.q25, first.q75) == (0, 3, 2.0, 1.5, 3.0)
    assert first.minutes == pytest.approx(1.5)
    assert (last.bucket, last.count, last.median) == (len(BUCKETS) - 2, 1, 0.5)
    assert bucket_label(0) == "0-2 min" and bucket_label(len(BUCKETS) - 2) == "> 8 min"
    assert curves({**rec, "fleet": None}) == {}


def test_targets_name_the_worst_bucket_and_the_pooled_ratio():
    minutes = {"v0": 1.0, "v1": 3.0, "v2": 9.0}
    family = {v: "fam" for v in minutes}
    rec = record({"local": {"v0": 1.0, "v1": 1.0, "v2": 1.0},
                  "pooled": {"v0": 0.5, "v1": 0.5, "v2": 0.25},
                  "personalized": {"v0": 0.5, "v1": 1.2, "v2": 0.5}}, minutes, family)
    (t,) = targets(rec)
    assert (t.personalized, t.local, t.pooled) == ("personalized", "local", "pooled")
    assert t.worst_bucket == 1 and t.worst_local_ratio == pytest.approx(1.2) and not t.local_met
    assert t.largest_bucket == 4 and t.pooled_ratio == pytest.approx(2.0) and t.pooled_met is False
    rec["rmse"]["personalized"]["v1"]["wave"] = 0.9
    rec["rmse"]["personalized"]["v2"]["wave"] = 0.2
    (t,) = targets(rec)
    assert t.local_met and t.pooled_met and t.worst_local_ratio == pytest.approx(0.9)


def test_figure_is_a_png_and_none_without_a_fleet():
    minutes = {f"v{i}": 0.5 + i for i in range(10)}
    family = {v: ("fa" if i % 2 else "fb") for i, v in enumerate(minutes)}
    rec = record({"local": {v: 1.0 / (1 + m) for v, m in minutes.items()},
                  "personalized": {v: 0.5 / (1 + m) for v, m in minutes.items()}}, minutes, family)
    png = learning_curve_figure(rec)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert learning_curve_figure({**rec, "fleet": None}) is None
    assert not any(math.isnan(p.median) for pts in curves(rec)["fa"].values() for p in pts)
