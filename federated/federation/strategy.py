"""Aggregation of vehicle replies (Algorithm 1, Eq. 6) and reply validation.

FedAvg: θ̂ = Σ_v α_v θ_v with α_v = N_v / Σ_u N_u over the replies accepted this round,
applied to every entry of the shared-parameter record, in the space the model stores
them (for the GP: log σ_o, log l, log σ_ε and the mean weights; see :mod:`federated.model.gp.gaussian_process`).

:func:`check_reply` is the one rule for what a coordinator accepts, whatever carries the
replies (in-process runner or Flower): the declared names and shapes, finite values
inside the model's plausible box, a positive integer count.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from federated.federation.client import Reply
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


class FedAvg:
    """Weighted parameter averaging with reply validation and a minimum reply count."""

    def __init__(
        self,
        template: Mapping[str, np.ndarray],
        bounds: Mapping[str, tuple[float, float]],
        min_replies: int = 1,
    ):
        if min_replies < 1:
            raise ValueError("min_replies must be >= 1")
        self.template = {k: np.asarray(v, dtype=np.float64) for k, v in template.items()}
        self.bounds = dict(bounds)
        self.min_replies = int(min_replies)

    def check(self, reply: Reply) -> str | None:
        return check_reply(reply, self.template, self.bounds)

    def aggregate(self, replies: Sequence[Reply], start=None, round_index: int = 0) -> dict[str, np.ndarray]:
        """θ̂ = Σ α_v θ_v over ``replies`` (assumed checked); FederationError if too few.

        ``start`` (θ̂ the round began from) and ``round_index`` are unused here; a private
        strategy (:class:`federated.federation.privacy.DPFedAvg`) needs them.
        """
        if len(replies) < self.min_replies:
            raise FederationError(f"{len(replies)} valid replies, fewer than min_replies = {self.min_replies}")
        alpha = fedavg_weights(replies)
        return {
            name: np.einsum("v,v...->...", alpha, np.stack([np.asarray(r.params[name], dtype=np.float64) for r in replies]))
            for name in sorted(self.template)
        }

    @staticmethod
    def global_loss(replies: Sequence[Reply], key: str = "loss_at_global") -> float:
        """Σ α_v L_v(θ̂): the global loss of Eq. 4 at the parameters the round started from."""
        alpha = fedavg_weights(replies)
        return float(sum(a * r.metrics[key] for a, r in zip(alpha, replies)))
