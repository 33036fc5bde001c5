"""IFCA (Ghosh et al. 2020): k cluster models; each vehicle trains the one with the lowest loss on its data.

θ̂ is one record of k cluster models, ``c<j>.<name>`` (j = 0 … k−1). Each round vehicle v
evaluates every cluster model's loss on its data (the family's round loss), takes

    j_v = argmin_j L_v(θ_j)      (ties: the lowest j)

and runs FedAvg's U local steps from θ_{j_v}; it replies the record with its c<j_v> trained and
the others as sent, and its cluster in the reply's metrics (``cluster``). The server averages
each cluster over the vehicles that took it (FedAvg's α within the cluster); a cluster no
vehicle took stays. The round record keeps every vehicle's cluster (``details.clusters``).

All k models start at θ₀, so in round 0 every vehicle takes cluster 0 and trains from θ₀; the
server then seeds the k clusters from those k local models (farthest-point: the reply nearest
the fleet's mean first, then each next the reply farthest from those chosen, Euclidean over the
record; each cluster the FedAvg mean of the replies nearest its seed): deterministic, and a
cluster model starts in each group of vehicles whose local models differ. ``k`` ≥ 1 and at
most the fleet's vehicles; k = 1 is FedAvg. The method's model of a vehicle is its lowest-loss
cluster model (the ``cluster`` personalization).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from federated.federation.client import Reply, fit_many
from federated.federation.strategies.domain import integer, private_problem
from federated.federation.strategies.fedavg import FedAvg
from federated.federation.strategies.personal import each_or_alone, started
from federated.federation.strategy import check_reply, fedavg_weights

CLUSTER = "cluster"  # the reply's metric: the cluster the vehicle trained
_PREFIXED = re.compile(r"^c(\d+)\.(.+)$")


@dataclass(frozen=True)
class IFCAOptions:
    """``k``: the number of cluster models (≥ 1, ≤ the fleet's vehicles)."""

    k: int | str = 2

    def __post_init__(self):
        integer("k", self.k, 1, folds=True)


def prefixed(j: int, name: str) -> str:
    return f"c{j}.{name}"


def clusters_of(params) -> list[dict[str, np.ndarray]]:
    """The k cluster records of an IFCA record (``c<j>.<name>``), in j order."""
    found: dict[int, dict[str, np.ndarray]] = {}
    for key, value in params.items():
        match = _PREFIXED.match(key)
        if match is None:
            raise ValueError(f"{key!r} is not a cluster model's parameter (c<j>.<name>)")
        found.setdefault(int(match.group(1)), {})[match.group(2)] = np.asarray(value, dtype=np.float64)
    return [found[j] for j in sorted(found)]


def joined(clusters) -> dict[str, np.ndarray]:
    """One IFCA record of cluster records."""
    return {prefixed(j, k): np.array(v, dtype=np.float64) for j, c in enumerate(clusters) for k, v in c.items()}


def cluster_losses(clients, clusters) -> list:
    """Per client its losses under every cluster model ([L_v(θ_j)]), or the exception its evaluation raised."""
    def work(group):
        per_cluster = [group[0].family.losses(started(group, [c] * len(group)), [x.z for x in group],
                                              [x.t for x in group], group[0].settings.eval_cap,
                                              [x.vehicle for x in group]) for c in clusters]
        return [[float(per_cluster[j][i]) for j in range(len(clusters))] for i in range(len(group))]

    return each_or_alone(clients, work)


def lowest(losses) -> int:
    """The cluster of lowest loss (ties and NaN: the lowest index among the best)."""
    values = np.where(np.isfinite(losses), losses, np.inf)
    return int(np.argmin(values))


class IFCA(FedAvg):
    """k cluster models (see the module docstring)."""

    name = "ifca"
    grid = {"k": (1, 2, 3)}
    Options = IFCAOptions

    def __init__(self, template, bounds, min_replies: int = 1, options=None):
        single = dict(template)
        single_bounds = dict(bounds)
        if single and all(_PREFIXED.match(k) for k in single):  # already the k-cluster record (the ServerApp's)
            single = clusters_of(single)[0]
            single_bounds = {_PREFIXED.match(k).group(2): b for k, b in bounds.items() if k.startswith("c0.")}
        super().__init__(single, single_bounds, min_replies, options)
        self.single, self.single_bounds = self.template, self.bounds
        k = int(self.options.k)
        self.template = joined([self.single] * k)
        self.bounds = {prefixed(j, name): b for j in range(k) for name, b in self.single_bounds.items()}

    @classmethod
    def problem(cls, family, setup, options):
        vehicles = getattr(getattr(setup, "experiment", None), "vehicles", None)
        if vehicles and not getattr(setup.experiment, "segment_data", False) and isinstance(options.k, int) \
                and options.k > len(vehicles):
            return f"k: {options.k} cluster models for {len(vehicles)} vehicles (k must be <= the fleet's vehicles)"
        return private_problem(cls, setup)

    def initial(self, params):
        return joined([dict(params)] * int(self.options.k))

    def check(self, reply):
        """A round's reply is the k-cluster record; a personalized one (from a node) one cluster's model."""
        if set(reply.params) == set(self.single):
            return check_reply(reply, self.single, self.single_bounds)
        return super().check(reply)

    def update(self, clients, params, round_index, instructions, states):
        clusters = clusters_of(params)
        losses = cluster_losses(clients, clusters)
        outcomes: list = [None] * len(clients)
        chosen: dict[int, list[int]] = {}
        for i, row in enumerate(losses):
            if isinstance(row, Exception):
                outcomes[i] = row
            else:
                chosen.setdefault(lowest(row), []).append(i)
        for j, members in sorted(chosen.items()):
            for i, reply in zip(members, fit_many([clients[i] for i in members], clusters[j], round_index)):
                if isinstance(reply, Exception):
                    outcomes[i] = reply
                    continue
                record = [reply.params if m == j else clusters[m] for m in range(len(clusters))]
                outcomes[i] = Reply(vehicle=reply.vehicle, params=joined(record), num_examples=reply.num_examples,
                                    metrics={**reply.metrics, CLUSTER: float(j)})
        return outcomes, states

    def details(self, replies, round_index):
        return {"clusters": {r.vehicle: int(r.metrics[CLUSTER]) for r in replies}}

    def aggregate(self, replies, start=None, round_index=0):
        self.enough(replies)
        k = int(self.options.k)
        trained = [clusters_of(r.params)[int(r.metrics[CLUSTER])] for r in replies]
        if round_index == 0:
            return joined(seeded_clusters(trained, fedavg_weights(replies), k))
        current = clusters_of(start) if start is not None else clusters_of(self.template)
        out = []
        for j in range(k):
            members = [i for i, r in enumerate(replies) if int(r.metrics[CLUSTER]) == j]
            if not members:
                out.append(current[j])
                continue
            weights = fedavg_weights([replies[i] for i in members])
            out.append({name: np.einsum("v,v...->...", weights, np.stack([trained[i][name] for i in members]))
                        for name in sorted(self.single)})
        return joined(out)


def _flat(record) -> np.ndarray:
    return np.concatenate([np.asarray(record[k], dtype=np.float64).ravel() for k in sorted(record)])


def seeded_clusters(records, weights: np.ndarray, k: int) -> list[dict[str, np.ndarray]]:
    """k cluster records from the vehicles' ``records`` (FedAvg ``weights``): farthest-point seeds, then each cluster
    the weighted mean of the records nearest its seed (see the module docstring); a cluster without records (more
    clusters than distinct records) is its seed."""
    points = np.stack([_flat(r) for r in records])
    mean = weights @ points
    seeds = [int(np.argmin(np.linalg.norm(points - mean, axis=1)))]
    while len(seeds) < k:
        nearest = np.min(np.stack([np.linalg.norm(points - points[s], axis=1) for s in seeds]), axis=0)
        nearest[seeds] = -1.0
        seeds.append(int(np.argmax(nearest)))
    owner = np.argmin(np.stack([np.linalg.norm(points - points[s], axis=1) for s in seeds]), axis=0)
    out = []
    for j, seed in enumerate(seeds):
        members = np.flatnonzero(owner == j)
        if members.size == 0:
            out.append({n: np.array(v) for n, v in records[seed].items()})
            continue
        w = weights[members] / weights[members].sum()
        out.append({n: np.einsum("v,v...->...", w, np.stack([records[i][n] for i in members])) for n in records[0]})
    return out
