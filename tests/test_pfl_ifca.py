"""IFCA (federated.federation.strategies.ifca) and its ``cluster`` personalization: k cluster models in one
record, each vehicle training the one of lowest loss on its data, the server averaging each cluster over its
vehicles, every round's clusters in the round record."""
from __future__ import annotations

import numpy as np
import pytest

from federated.federation.inprocess import run_inprocess
from federated.federation.strategies.cluster import Cluster
from federated.federation.strategies.ifca import IFCAOptions, cluster_losses, clusters_of, joined

from pfl_fleet import fleet, norm, strategy, theta0


def test_k_one_is_fedavg_round_by_round():
    seen = {}
    for method in ("ifca", "federated"):
        s = strategy(method, k=1) if method == "ifca" else strategy(method)
        rounds = []
        run_inprocess(fleet(), s.initial(theta0()), s, 3, progress=False, on_round=lambda r, p: rounds.append(p))
        seen[method] = rounds
    for ifca, fedavg in zip(seen["ifca"], seen["federated"]):
        for k, v in fedavg.items():
            np.testing.assert_allclose(ifca[f"c0.{k}"], v, rtol=1e-12)


def test_each_vehicle_trains_its_lowest_loss_cluster_and_each_cluster_averages_its_own():
    s, clients = strategy("ifca", k=2), fleet()
    result = run_inprocess(clients, s.initial(theta0()), s, 2, progress=False)
    theta = result.params
    clusters = clusters_of(theta)
    losses = cluster_losses(clients, clusters)
    replies, _ = s.update(clients, theta, 2, {}, {})
    for client, row, reply in zip(clients, losses, replies):
        j = int(np.argmin(row))
        assert reply.metrics["cluster"] == j
        mine = clusters_of(reply.params)
        assert norm(mine[1 - j], clusters[1 - j]) == 0.0 and norm(mine[j], clusters[j]) > 0.0
    new = clusters_of(s.aggregate(replies, start=theta, round_index=2))
    for j in range(2):
        members = [r for r in replies if r.metrics["cluster"] == j]
        n = np.array([r.num_examples for r in members], dtype=float)
        for name, v in new[j].items():
            want = sum(w * clusters_of(r.params)[j][name] for w, r in zip(n / n.sum(), members))
            np.testing.assert_allclose(v, want, rtol=1e-12)


def test_the_two_groups_end_in_two_clusters_recorded_every_round():
    s, clients = strategy("ifca", k=2), fleet(6)
    result = run_inprocess(clients, s.initial(theta0()), s, 3, progress=False)
    assert [sorted(h.details["clusters"]) for h in result.history] == [[c.vehicle for c in clients]] * 3
    assert set(result.history[0].details["clusters"].values()) == {0}  # round 0: every cluster is θ₀
    last = result.history[-1].details["clusters"]
    even = {last[f"v{i}"] for i in range(0, 6, 2)}
    odd = {last[f"v{i}"] for i in range(1, 6, 2)}
    assert len(even) == 1 and len(odd) == 1 and even != odd  # purity 1.0 against the two groups
    models = Cluster().personalize(clients, result.params, {}, {})
    for client, model in zip(clients, models):
        j = int(np.argmin(cluster_losses([client], clusters_of(result.params))[0]))
        assert norm(model.get_shared(), clusters_of(result.params)[j]) == 0.0
    assert result.history[-1].to_dict()["details"]["clusters"] == last


def test_the_record_carries_prefixed_cluster_models_and_the_server_rebuilds_it():
    s = strategy("ifca", k=3)
    assert sorted(s.template) == sorted(f"c{j}.{k}" for j in range(3) for k in theta0())
    again = type(s)(s.template, s.bounds, 1, s.options)  # the ServerApp builds it from the run's record
    assert again.template.keys() == s.template.keys() and again.bounds == s.bounds
    assert joined(clusters_of(s.template)).keys() == s.template.keys()


@pytest.mark.parametrize("k", [0, -1, 1.5, True])
def test_k_out_of_domain_is_refused(k):
    with pytest.raises(ValueError, match="^k: must be an integer >= 1"):
        IFCAOptions(k=k)
