"""Which vehicles ``make replay`` drives: all of them, or a seeded sample stratified by family.

``[replay] sample = n`` (n ≥ 1): a fleet (``[fleet]``) gives each family
n_f = round(n·share_f) vehicles by largest remainder (at least one a family while
n ≥ the number of families), drawn without replacement; an experiment without a fleet
draws n of its vehicles. The draw is seeded by the experiment seed only
(``numpy.random.SeedSequence([seed, crc32("replay-sample")])``), so the same config
replays the same vehicles; the result keeps the config's vehicle order.
"""
from __future__ import annotations

import zlib

import numpy as np

from sim.config.experiment import ExperimentConfig


def vehicle_families(exp: ExperimentConfig) -> dict[str, str]:
    """``{vehicle: family}``: the fleet's draw, else every vehicle its own class's name."""
    if exp.fleet is not None:
        drawn = dict(exp.fleet.vehicle_family)
        return {v: drawn.get(v, exp.vehicles[v].class_name) for v in exp.vehicles}
    return {v: spec.class_name for v, spec in exp.vehicles.items()}


def _allocation(sizes: dict[str, int], n: int) -> dict[str, int]:
    """Largest-remainder split of ``n`` over groups in proportion to ``sizes``, capped by each size."""
    total = sum(sizes.values())
    quota = {g: n * s / total for g, s in sizes.items()}
    counts = {g: min(sizes[g], int(q)) for g, q in quota.items()}
    if n >= len(sizes):  # every family represented
        counts = {g: max(1, c) for g, c in counts.items()}
    order = sorted(sizes, key=lambda g: (-(quota[g] - int(quota[g])), g))
    while sum(counts.values()) < n:
        for g in order:
            if sum(counts.values()) < n and counts[g] < sizes[g]:
                counts[g] += 1
    while sum(counts.values()) > n:  # the one-a-family floor overshot: trim the largest
        g = max(counts, key=lambda k: (counts[k], k))
        counts[g] -= 1
    return counts


def replay_vehicles(exp: ExperimentConfig, sample: int | None) -> tuple[str, ...]:
    """The vehicles to replay (see the module docstring); all when ``sample`` is None or ≥ the fleet."""
    names = list(exp.vehicles)
    if sample is None or sample >= len(names):
        return tuple(names)
    families = vehicle_families(exp)
    groups: dict[str, list[str]] = {}
    for v in names:
        groups.setdefault(families[v], []).append(v)
    if exp.fleet is None:
        groups = {"all": names}
    counts = _allocation({g: len(vs) for g, vs in groups.items()}, sample)
    rng = np.random.default_rng(np.random.SeedSequence([exp.seed, zlib.crc32(b"replay-sample")]))
    chosen: set[str] = set()
    for g in sorted(groups):
        members = groups[g]
        chosen.update(members[i] for i in rng.choice(len(members), size=counts[g], replace=False))
    return tuple(v for v in names if v in chosen)
