"""IFCA's personalization: each vehicle takes the cluster model of lowest loss on its own data.

From θ̂ (IFCA's k cluster models), j_v = argmin_j L_v(θ_j) (the family's round loss, ties the
lowest j), and the vehicle's model is θ_{j_v} conditioned on its own data.
"""
from __future__ import annotations

from federated.federation.strategies.ifca import cluster_losses, clusters_of, lowest
from federated.federation.strategy import Personalization


class Cluster(Personalization):
    """The lowest-loss cluster model (see the module docstring)."""

    name = "cluster"
    standalone = True

    def personalize(self, clients, params, instructions, states) -> list:
        clusters = clusters_of(params)
        out = []
        for client, row in zip(clients, cluster_losses(clients, clusters)):
            if isinstance(row, Exception):
                raise row
            out.append(client.conditioned(clusters[lowest(row)]))
        return out
