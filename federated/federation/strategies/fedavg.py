"""FedAvg (McMahan et al. 2017; the paper's Algorithm 1, Eq. 6): θ̂ = Σ_v α_v θ_v, α_v = N_v / Σ_u N_u.

Each vehicle runs U local steps from θ̂ (:meth:`Strategy.update`); the server averages every entry
of the shared record over the replies accepted this round, in the space the model stores them
(for the GP: log σ_o, log l, log σ_ε and the mean weights).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from federated.federation.client import Reply
from federated.federation.strategy import Strategy, weighted_mean


class FedAvg(Strategy):
    """Weighted parameter averaging with reply validation and a minimum reply count."""

    name = "fedavg"

    def aggregate(self, replies: Sequence[Reply], start=None, round_index: int = 0) -> dict[str, np.ndarray]:
        """θ̂ = Σ α_v θ_v over ``replies`` (assumed checked); FederationError if too few.

        ``start`` (θ̂ the round began from) and ``round_index`` are unused here; a private
        strategy (:class:`federated.federation.privacy.Private`) needs them.
        """
        self.enough(replies)
        return weighted_mean(replies, self.template)
