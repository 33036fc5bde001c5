"""report.md section of a clustered method's clusters (IFCA) against the vehicles' known groups; None otherwise.

A method whose round records keep each vehicle's cluster (``rounds.<method>[r].details.clusters``,
:mod:`federated.federation.strategies.ifca`) is compared, at its last round, with what the
experiment knows of its vehicles: a fleet's families (metrics.json ``fleet.vehicle_family``),
else the vehicles' classes (``settings.vehicles.<v>.class``). Two numbers:

- purity: the share of vehicles in their cluster's most common group, (1/N)·Σ_j max_g n_jg
  (1.0: no cluster mixes groups; it says nothing of a group split over clusters);
- the adjusted Rand index (Hubert and Arabie 1985): agreement of the two partitions over every
  pair of vehicles, corrected for chance (1.0 identical, about 0 at chance); undefined ("—")
  when both partitions put every vehicle alone or all together, as with one vehicle per class.

Where every vehicle is of one group (exp1's one class, recorded cars, all of class ``recorded``) there is
nothing to score: the clusters are listed, without purity or ARI (a purity of 1 would say nothing).
"""
from __future__ import annotations

from collections import Counter
from math import comb

from federated.report.results import ExperimentResults


def last_clusters(metrics: dict) -> dict[str, dict[str, int]]:
    """{method: {vehicle: cluster}} of each method's last round that records clusters."""
    out = {}
    for method, rounds in metrics.get("rounds", {}).items():
        for record in reversed(rounds or []):
            clusters = (record.get("details") or {}).get("clusters")
            if clusters:
                out[method] = {v: int(j) for v, j in clusters.items()}
                break
    return out


def known_groups(metrics: dict) -> tuple[str, dict[str, str]] | None:
    """("families" | "classes", {vehicle: group}), or None when the vehicles have no known group."""
    families = (metrics.get("fleet") or {}).get("vehicle_family")
    if families:
        return "families", dict(families)
    vehicles = (metrics.get("settings") or {}).get("vehicles") or {}
    classes = {v: spec.get("class") for v, spec in vehicles.items() if isinstance(spec, dict) and spec.get("class")}
    return ("classes", classes) if classes else None


def purity(clusters: dict[str, int], groups: dict[str, str]) -> float:
    """(1/N)·Σ_j max_g n_jg over the vehicles in both."""
    common = [v for v in clusters if v in groups]
    per_cluster: dict[int, Counter] = {}
    for v in common:
        per_cluster.setdefault(clusters[v], Counter())[groups[v]] += 1
    return sum(c.most_common(1)[0][1] for c in per_cluster.values()) / len(common)


def adjusted_rand_index(clusters: dict[str, int], groups: dict[str, str]) -> float | None:
    """ARI of the two partitions over the vehicles in both; None where it is undefined (0/0)."""
    common = [v for v in clusters if v in groups]
    pairs = Counter((clusters[v], groups[v]) for v in common)
    index = sum(comb(n, 2) for n in pairs.values())
    a = sum(comb(n, 2) for n in Counter(clusters[v] for v in common).values())
    b = sum(comb(n, 2) for n in Counter(groups[v] for v in common).values())
    total = comb(len(common), 2)
    if total == 0:
        return None
    expected = a * b / total
    top = (a + b) / 2
    if top == expected:
        return None
    return (index - expected) / (top - expected)


def section_clusters(results: ExperimentResults) -> str | None:
    metrics = results.metrics
    found = last_clusters(metrics)
    known = known_groups(metrics)
    if not found or known is None:
        return None
    what, groups = known
    one_group = len(set(groups.values())) < 2
    out = ["## Clusters", "",
           f"Each clustered method's clusters at its last round against the vehicles' {what} (purity: the share of "
           "vehicles in their cluster's most common group; ARI: the adjusted Rand index, 1 identical, about 0 at "
           "chance, — where undefined):", ""]
    for method in results.methods.order(found):
        clusters = found[method]
        members: dict[int, Counter] = {}
        for v, j in clusters.items():
            members.setdefault(j, Counter())[groups.get(v, "?")] += 1
        parts = "; ".join(f"cluster {j}: " + ", ".join(f"{g} {n}" for g, n in sorted(c.items()))
                          for j, c in sorted(members.items()))
        line = f"- `{method}`: {len(members)} cluster(s) of {len(clusters)} vehicles ({parts})"
        if one_group:
            out.append(line + f"; the vehicles are all of one of the {what}: nothing to score.")
            continue
        ari = adjusted_rand_index(clusters, groups)
        out.append(line + f"; purity {purity(clusters, groups):.2f}, ARI {'—' if ari is None else f'{ari:.2f}'}.")
    return "\n".join(out) + "\n"


__all__ = ["adjusted_rand_index", "known_groups", "last_clusters", "purity", "section_clusters"]
