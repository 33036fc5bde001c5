"""The clusters section of report.md: IFCA's last-round clusters against the vehicles' known classes or a
fleet's families (purity, adjusted Rand index), from metrics.json as training writes it."""
from __future__ import annotations

import json

import pytest

from federated.report.cluster_sections import adjusted_rand_index, purity, section_clusters
from federated.report.results import ExperimentResults


def as_partition(labels):
    return {f"v{i}": label for i, label in enumerate(labels)}


def test_purity_and_ari_of_known_partitions():
    truth = as_partition(["a", "a", "a", "b", "b", "b"])
    # the textbook example (scikit-learn's adjusted_rand_score docs): 0.2424…
    assert adjusted_rand_index(as_partition([0, 0, 1, 1, 2, 2]), truth) == pytest.approx(8 / 33, rel=1e-12)
    assert purity(as_partition([0, 0, 1, 1, 2, 2]), truth) == pytest.approx(5 / 6)
    # the same partition under other cluster numbers: identical
    assert adjusted_rand_index(as_partition([1, 1, 1, 0, 0, 0]), truth) == pytest.approx(1.0)
    assert purity(as_partition([1, 1, 1, 0, 0, 0]), truth) == 1.0
    # one cluster for everyone: pure only if there is one group; ARI 0 (chance)
    assert purity(as_partition([0] * 6), truth) == 0.5
    assert adjusted_rand_index(as_partition([0] * 6), truth) == pytest.approx(0.0)
    # one vehicle per class, each its own cluster: the index is 0/0
    assert adjusted_rand_index(as_partition([0, 1]), as_partition(["a", "b"])) is None


def write_metrics(tmp_path, clusters_by_round, vehicles=None, fleet=None):
    metrics = {"experiment": "x", "rounds": {"ifca_mean": [{"global_loss": 0.0, "details": {"clusters": c}}
                                                            for c in clusters_by_round]},
               "settings": {"vehicles": vehicles or {}}}
    if fleet is not None:
        metrics["fleet"] = fleet
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    return ExperimentResults(tmp_path)


def test_the_section_reads_the_last_round_against_the_classes(tmp_path):
    vehicles = {v: {"class": c} for v, c in (("a1", "acc"), ("a2", "acc"), ("p1", "passive"), ("p2", "passive"))}
    first = {"a1": 0, "a2": 0, "p1": 0, "p2": 0}
    last = {"a1": 1, "a2": 1, "p1": 0, "p2": 1}
    text = section_clusters(write_metrics(tmp_path, [first, last], vehicles))
    assert "against the vehicles' classes" in text
    assert "`ifca_mean`: 2 cluster(s) of 4 vehicles (cluster 0: passive 1; cluster 1: acc 2, passive 1)" in text
    assert "purity 0.75" in text


def test_a_fleet_is_compared_with_its_families(tmp_path):
    fleet = {"families": ["idm", "law"], "vehicle_family": {"f0": "idm", "f1": "idm", "f2": "law", "f3": "law"}}
    vehicles = {v: {"class": v} for v in ("f0", "f1", "f2", "f3")}  # a fleet vehicle's class is its own
    text = section_clusters(write_metrics(tmp_path, [{"f0": 0, "f1": 0, "f2": 1, "f3": 1}], vehicles, fleet))
    assert "against the vehicles' families" in text and "purity 1.00, ARI 1.00" in text


def test_no_section_without_clusters_or_groups(tmp_path):
    assert section_clusters(write_metrics(tmp_path, [{}], {"a": {"class": "c"}})) is None
    assert section_clusters(write_metrics(tmp_path, [{"a": 0}], {})) is None


def test_vehicles_of_one_class_are_listed_not_scored(tmp_path):
    """exp1's three cars are of one class, recorded cars all "recorded": a purity of 1 would say nothing."""
    results = write_metrics(tmp_path, [{"a": 0, "b": 1, "c": 0}],
                            vehicles={v: {"class": "acc"} for v in "abc"})
    text = section_clusters(results)
    assert "cluster 0: acc 2; cluster 1: acc 1" in text and "nothing to score" in text
    assert "purity" not in text.split("ARI:")[1]  # only the heading explains the two numbers
