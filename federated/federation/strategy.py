"""Federated strategies and personalizations: the protocol (Flower's verbs), and the rules every one shares.

A **strategy** (one module of :mod:`federated.federation.strategies`, registered by name in
:mod:`federated.registry`) runs a round of Algorithm 1 in four verbs:

- ``configure(round_index, params) -> instructions``: server side, what every vehicle receives
  with θ̂ beside it (a flat ``{key: number | str}``, e.g. FedProx's μ; Flower carries it as a
  ``ConfigRecord``);
- ``update(clients, params, round_index, instructions, states) -> (outcomes, states)``: vehicle
  side, each client's :class:`~federated.federation.client.Reply` (or the exception its work
  raised) from θ̂; ``states`` ``{vehicle: {name: array}}`` is what the strategy keeps on the vehicle
  between rounds (a personal model, a control variate), in memory in-process and in the node's
  own storage on Flower; a strategy without client state returns it as it came;
- ``check(reply) -> str | None``: why a reply is rejected (:func:`check_reply`: names, shapes,
  finite, inside the model's plausible box, a positive count);
- ``aggregate(replies, start, round_index) -> params``: θ̂ of the next round from the accepted
  replies; ``global_loss(replies)``: the round's loss at the θ̂ it started from.

A **personalization** (``eq8``, ...) turns the last θ̂ into each vehicle's own parameters:
``configure(clients, params) -> (instructions, record)`` on the coordinator (e.g. a weight
chosen on training folds; ``record``: what metrics.json keeps of the choice, or None) and
``personalize(clients, params, instructions, states) -> [model]`` on the vehicle (each conditioned on the
vehicle's own data; what a Flower node sends back is its ``get_shared()``).

:class:`Strategy` holds the shared parts (the reply rule, ``min_replies``, FedAvg's weights for
the global loss); a strategy subclasses it and writes ``aggregate`` (and ``configure``/``update``
where its vehicles do something else than FedAvg's U local steps from θ̂).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from federated.federation.client import Reply, fit_many
from federated.model.families.protocol import NoOptions
from federated.model.params import params_problem


class FederationError(RuntimeError):
    """A round could not aggregate (too few valid replies)."""


def check_reply(
    reply: Reply,
    template: Mapping[str, np.ndarray],
    bounds: Mapping[str, tuple[float, float]],
) -> str | None:
    """Why ``reply`` must be rejected, or ``None`` if it is acceptable.

    ``template`` gives the expected names and shapes; ``bounds`` the plausible closed
    interval of each parameter's entries (a reply outside it is "wildly out of range").
    """
    n = reply.num_examples
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        return f"num_examples must be a positive integer, got {n!r}"
    return params_problem(reply.params, template, bounds)


def fedavg_weights(replies: Sequence[Reply]) -> np.ndarray:
    """α_v = N_v / Σ N (Algorithm 1), in the order of ``replies``."""
    counts = np.array([r.num_examples for r in replies], dtype=np.float64)
    return counts / counts.sum()


def weighted_mean(replies: Sequence[Reply], names) -> dict[str, np.ndarray]:
    """Σ_v α_v θ_v of every parameter in ``names`` (α: :func:`fedavg_weights`)."""
    alpha = fedavg_weights(replies)
    return {name: np.einsum("v,v...->...", alpha, np.stack([np.asarray(r.params[name], dtype=np.float64) for r in replies]))
            for name in sorted(names)}


class Strategy:
    """The parts every strategy shares; a strategy subclasses it (see the module docstring).

    ``template``: θ₀ (the names and shapes of the shared record), ``bounds``: the plausible box of
    every entry, ``min_replies``: the accepted replies a round needs, ``options``: the strategy's
    ``Options`` (its keys of a ``[methods.<name>]`` table).
    """

    name: ClassVar[str] = ""
    Options: ClassVar[type] = NoOptions
    #: the stated grid of its key hyperparameter, {option: values}: what an option set to "folds" is chosen from on
    #: training folds (:mod:`federated.pipelines.tuning`)
    grid: ClassVar[dict[str, tuple]] = {}

    def __init__(self, template: Mapping[str, np.ndarray], bounds: Mapping[str, tuple[float, float]],
                 min_replies: int = 1, options: Any = None):
        if min_replies < 1:
            raise ValueError("min_replies must be >= 1")
        self.template = {k: np.asarray(v, dtype=np.float64) for k, v in template.items()}
        self.bounds = dict(bounds)
        self.min_replies = int(min_replies)
        self.options = options if options is not None else self.Options()

    @classmethod
    def problem(cls, family: Any, setup: Any, options: Any) -> str | None:
        """Why the strategy with ``options`` cannot run over ``family`` on ``setup``'s experiment (None: it can);
        checked when the config loads, the method named in the ``error:`` line."""
        return None

    def initial(self, params: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """θ̂ of the first round from the family's θ₀ (the record itself by default; IFCA: its k cluster models)."""
        return {k: np.array(v, dtype=np.float64, copy=True) for k, v in params.items()}

    def details(self, replies: Sequence[Reply], round_index: int) -> dict[str, Any]:
        """What the round record keeps of the strategy's round beside the loss (plain values; none by default)."""
        return {}

    def configure(self, round_index: int, params: Mapping[str, np.ndarray]) -> dict[str, Any]:
        """Instructions every vehicle receives with θ̂ (none by default)."""
        return {}

    def update(self, clients: Sequence, params: dict[str, np.ndarray], round_index: int, instructions: Mapping,
               states: dict) -> tuple[list, dict]:
        """Every client's U local steps from θ̂, batched (:func:`~federated.federation.client.fit_many`)."""
        return fit_many(clients, params, round_index), states

    def check(self, reply: Reply) -> str | None:
        return check_reply(reply, self.template, self.bounds)

    def enough(self, replies: Sequence[Reply]) -> None:
        """FederationError if fewer than ``min_replies`` replies."""
        if len(replies) < self.min_replies:
            raise FederationError(f"{len(replies)} valid replies, fewer than min_replies = {self.min_replies}")

    @staticmethod
    def global_loss(replies: Sequence[Reply], key: str = "loss_at_global") -> float:
        """Σ α_v L_v(θ̂): the global loss of Eq. 4 at the parameters the round started from."""
        alpha = fedavg_weights(replies)
        return float(sum(a * r.metrics[key] for a, r in zip(alpha, replies)))


class Personalization:
    """The parts every personalization shares (see the module docstring); ``fed``: the ``[federated]`` settings."""

    name: ClassVar[str] = ""
    Options: ClassVar[type] = NoOptions
    #: whether its method stands alone (it reads what the strategy left on the vehicles: Ditto's personal models),
    #: else the config must also train the federation's unpersonalized method (``federated`` beside ``personalized``)
    standalone: ClassVar[bool] = False

    def __init__(self, options: Any = None, fed: Any = None):
        self.options = options if options is not None else self.Options()
        self.fed = fed

    @classmethod
    def problem(cls, family: Any, setup: Any, options: Any) -> str | None:
        """Why the personalization cannot run over ``family`` on ``setup``'s experiment (None: it can)."""
        return None

    def configure(self, clients: Sequence, params: Mapping[str, np.ndarray]) -> tuple[dict[str, Any], dict | None]:
        """Instructions every vehicle personalizes with, and the record of how they were chosen (none by default)."""
        return {}, None

    def model_from(self, client, params: Mapping[str, np.ndarray]):
        """The vehicle's personalized model from the record its node sent back (``personalize``'s model's
        ``get_shared()``, on Flower): by default those parameters conditioned on the vehicle's own data."""
        return client.conditioned(dict(params))
