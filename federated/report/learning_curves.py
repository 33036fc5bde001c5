"""Fleet learning curves from metrics.json: test rollout RMSE against minutes of own data.

A vehicle's amount of data is m_v = N_v·dt/60 minutes (N_v = its training pairs,
metrics.json ``num_examples``, dt = ``settings.step_length``); its score is the mean over
its test scenarios of the rollout speed RMSE (m/s, ``rmse``). Vehicles are grouped by
family (metrics.json ``fleet.vehicle_family``) and by data-size bucket
(:data:`BUCKETS`, minutes, left-open right-closed); per (family, method, bucket) the
curve gives the median and the interquartile range (25th-75th percentile) over its
vehicles. Only test scenarios are scored and nothing is chosen on them.

Checks, per family, for the median vehicle: each personalized method ≤ its local method in
every bucket and ≤ its pooled method in the largest bucket, its local and pooled being of
the same family and options (:meth:`federated.report.roles.ReportMethods.of`:
``personalized`` vs ``local``/``pooled``, ``personalized_mean`` vs ``local_mean``/``pooled_mean``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from federated.report.roles import Role, methods_of

#: Data-size bucket edges (minutes): (0, 2], (2, 4], (4, 6], (6, 8], (8, ∞).
BUCKETS = (0.0, 2.0, 4.0, 6.0, 8.0, math.inf)


def bucket_label(i: int) -> str:
    lo, hi = BUCKETS[i], BUCKETS[i + 1]
    return f"> {lo:g} min" if math.isinf(hi) else f"{lo:g}-{hi:g} min"


def _bucket(minutes: float) -> int:
    for i in range(len(BUCKETS) - 1):
        if BUCKETS[i] < minutes <= BUCKETS[i + 1]:
            return i
    return 0


def _quantile(xs: list[float], q: float) -> float:
    """Linear-interpolation quantile (numpy's default) of a non-empty list."""
    s = sorted(xs)
    pos = q * (len(s) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


@dataclass(frozen=True)
class CurvePoint:
    """One (family, method, bucket): vehicles, their median minutes and RMSE quartiles (m/s)."""

    bucket: int
    count: int
    minutes: float
    median: float
    q25: float
    q75: float


def vehicle_minutes(metrics: dict) -> dict[str, float]:
    dt = float(metrics["settings"]["step_length"])
    return {v: n * dt / 60.0 for v, n in metrics["num_examples"].items()}


def vehicle_score(per_scenario: dict) -> float:
    """Mean test RMSE over a vehicle's test scenarios (m/s)."""
    values = list(per_scenario.values())
    return sum(values) / len(values)


def curves(metrics: dict) -> dict[str, dict[str, list[CurvePoint]]]:
    """``{family: {method: [CurvePoint per non-empty bucket]}}``, every method trained in table order; empty
    without a fleet."""
    fleet = metrics.get("fleet")
    if not fleet:
        return {}
    minutes = vehicle_minutes(metrics)
    rmse = metrics["rmse"]
    families = fleet["vehicle_family"]
    out: dict[str, dict[str, list[CurvePoint]]] = {}
    for family in sorted(set(families.values())):
        vehicles = [v for v, f in families.items() if f == family and v in minutes]
        for method in methods_of(metrics).order(rmse):
            groups: dict[int, list[str]] = {}
            for v in vehicles:
                if rmse[method].get(v):
                    groups.setdefault(_bucket(minutes[v]), []).append(v)
            points = []
            for b in sorted(groups):
                scores = [vehicle_score(rmse[method][v]) for v in groups[b]]
                points.append(CurvePoint(b, len(scores), _quantile([minutes[v] for v in groups[b]], 0.5),
                                         _quantile(scores, 0.5), _quantile(scores, 0.25), _quantile(scores, 0.75)))
            out.setdefault(family, {})[method] = points
    return out


@dataclass(frozen=True)
class TargetCheck:
    """One family's checks for one prior mean: worst personalized/local median ratio over the
    buckets (and which bucket), personalized/pooled at the largest bucket; met when ≤ 1."""

    family: str
    personalized: str
    local: str
    pooled: str | None  # None: the family has no pooled method
    worst_local_ratio: float
    worst_bucket: int
    pooled_ratio: float | None
    largest_bucket: int

    @property
    def local_met(self) -> bool:
        return self.worst_local_ratio <= 1.0

    @property
    def pooled_met(self) -> bool | None:
        return None if self.pooled_ratio is None else self.pooled_ratio <= 1.0


def targets(metrics: dict) -> list[TargetCheck]:
    """Every (family, personalized method) whose personalized and local methods were trained."""
    out = []
    methods = methods_of(metrics)
    for family, per_method in curves(metrics).items():
        for pers in methods.having(per_method, Role.PERSONALIZED):
            local, pooled = methods.of(pers, Role.LOCAL), methods.of(pers, Role.POOLED)
            if local not in per_method:
                continue
            p = {c.bucket: c.median for c in per_method[pers]}
            lo = {c.bucket: c.median for c in per_method[local]}
            ratios = {b: p[b] / lo[b] if lo[b] > 0 else math.inf for b in p if b in lo}
            if not ratios:
                continue
            worst = max(ratios, key=lambda b: (ratios[b], b))
            largest = max(p)
            po = {c.bucket: c.median for c in per_method.get(pooled, [])}
            pooled_ratio = p[largest] / po[largest] if largest in po and po[largest] > 0 else None
            out.append(TargetCheck(family, pers, local, pooled, ratios[worst], worst, pooled_ratio, largest))
    return out
