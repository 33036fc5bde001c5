"""Vehicle-level differential privacy of the shared parameters: DP-FedAvg with fixed clipping.

Central DP with a trusted aggregator (McMahan et al. 2018, "Learning differentially private
recurrent language models"; Flower's ``DifferentialPrivacyServerSideFixedClipping`` is the
same mechanism). Round r starts from θ̂_r; every accepted reply's update, flattened over
the whole shared record in the space it is averaged in (log-hyperparameters and mean
weights, names sorted), is clipped to L2 norm C and the clipped updates are summed; one
Gaussian draw is added to the sum and it is divided by the fleet size n fixed in advance:

    Δ_v = θ_v − θ̂_r,   Δ̄_v = Δ_v · min(1, C / ‖Δ_v‖₂)
    θ̂_{r+1} = Π_box( θ̂_r + (Σ_v Δ̄_v + N(0, (z·C)² I)) / n )

The weights are uniform (1/n, n = the configured fleet) and not α_v = N_v/ΣN: with
data-size weights one vehicle's influence on the sum is not bounded by C (and N_v itself is
private), with weights fixed in advance adding or removing one vehicle moves the sum by at
most C, the sensitivity the noise is calibrated to. A vehicle that misses a round counts
as a zero update. Π_box (projection onto the model's plausible box, ``param_bounds``) is
post-processing and costs no privacy. The noise comes from a generator seeded by (seed,
round), so a run is reproducible and the in-process and Flower runners draw the same noise.

Guarantee: each round is the Gaussian mechanism with noise multiplier z on an
add/remove-one-vehicle sensitivity of C, so the published sequence θ̂_1..θ̂_S is
(ε, δ)-DP for adjacent fleets that differ in one vehicle's whole dataset; ε is counted by
:mod:`federated.federation.accountant`. Everything a vehicle keeps (personalization,
conditioning on its own data) is post-processing on the vehicle.
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from federated.federation.client import Reply
from federated.federation.strategies.fedavg import FedAvg
from federated.model.gp.training import stream_seed

NOISE_STREAM = "dp-noise"


def flatten(params: Mapping[str, np.ndarray]) -> np.ndarray:
    """The shared record as one vector, entries of the names in sorted order."""
    return np.concatenate([np.asarray(params[k], dtype=np.float64).ravel() for k in sorted(params)])


def unflatten(vector: np.ndarray, template: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Inverse of :func:`flatten` for the names and shapes of ``template``."""
    out, at = {}, 0
    for name in sorted(template):
        shape = np.shape(template[name])
        size = int(np.prod(shape, dtype=np.int64))
        out[name] = np.array(vector[at:at + size], dtype=np.float64).reshape(shape)
        at += size
    return out


def clip(update: np.ndarray, clip_norm: float) -> np.ndarray:
    """Δ · min(1, C / ‖Δ‖₂): the update scaled into the L2 ball of radius C."""
    norm = float(np.linalg.norm(update))
    return update * min(1.0, clip_norm / norm) if norm > 0 else update.copy()


def gaussian_noise(size: int, std: float, seed: int, round_index: int) -> np.ndarray:
    """N(0, std²) of length ``size`` for one round, from (seed, round) alone."""
    rng = np.random.default_rng(stream_seed(seed, NOISE_STREAM, round_index, NOISE_STREAM))
    return rng.normal(0.0, std, size)


@dataclass(frozen=True)
class Mechanism:
    """What the aggregator needs: clip norm C (log/weight units), noise multiplier z, fleet size n, noise seed."""

    clip: float
    noise_multiplier: float
    fleet_size: int
    seed: int

    def __post_init__(self):
        if not self.clip > 0 or not self.noise_multiplier > 0 or self.fleet_size < 1:
            raise ValueError(f"need clip > 0, noise_multiplier > 0, fleet_size >= 1, got {self}")

    @property
    def noise_std(self) -> float:
        """σ = z·C, the std of the noise on the sum of clipped updates."""
        return self.noise_multiplier * self.clip

    def to_json(self) -> str:
        return json.dumps({"clip": self.clip, "noise_multiplier": self.noise_multiplier,
                           "fleet_size": self.fleet_size, "seed": self.seed}, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "Mechanism | None":
        if not text:
            return None
        raw = json.loads(text)
        return cls(float(raw["clip"]), float(raw["noise_multiplier"]), int(raw["fleet_size"]), int(raw["seed"]))


class Wrapping(FedAvg):
    """A strategy over another's vehicles: ``inner``'s ``configure`` and ``update`` (default FedAvg's U
    local steps), the wrapper's own ``aggregate``; ``norms`` collects the updates' ‖Δ_v‖₂."""

    def __init__(self, template, bounds, min_replies: int = 1, inner: FedAvg | None = None):
        super().__init__(template, bounds, min_replies)
        self.inner = inner
        self.norms: list[float] = []

    def configure(self, round_index, params):
        return {} if self.inner is None else self.inner.configure(round_index, params)

    def update(self, clients, params, round_index, instructions, states):
        if self.inner is None:
            return super().update(clients, params, round_index, instructions, states)
        return self.inner.update(clients, params, round_index, instructions, states)


class DPFedAvg(Wrapping):
    """A strategy's rounds with the module's mechanism: clipped updates, uniform 1/n, Gaussian noise.

    ``inner``: the strategy whose vehicles' work it keeps (``configure`` and ``update``; default
    FedAvg's U local steps, e.g. FedProx's proximal steps); the aggregation is always the
    mechanism's (:meth:`aggregate`), so a private strategy is any strategy whose server averages.
    ``norms`` collects every accepted update's ‖Δ_v‖₂ before clipping (the aggregator's
    own diagnostic; it is not published).
    """

    def __init__(self, template, bounds, mechanism: Mechanism, min_replies: int = 1, inner: FedAvg | None = None):
        super().__init__(template, bounds, min_replies, inner)
        self.mechanism = mechanism

    def aggregate(self, replies: Sequence[Reply], start=None, round_index: int = 0) -> dict[str, np.ndarray]:
        self.enough(replies)
        if start is None:
            raise ValueError("DPFedAvg.aggregate needs start= (θ̂ the round began from)")
        m = self.mechanism
        base = flatten(start)
        total = np.zeros_like(base)
        for reply in replies:
            update = flatten(reply.params) - base
            self.norms.append(float(np.linalg.norm(update)))
            total += clip(update, m.clip)
        noisy = base + (total + gaussian_noise(base.size, m.noise_std, m.seed, round_index)) / m.fleet_size
        params = unflatten(noisy, self.template)
        return {k: np.clip(v, *self.bounds[k]) for k, v in params.items()}

    @staticmethod
    def global_loss(replies: Sequence[Reply], key: str = "loss_at_global") -> float:
        """Uniform mean of the vehicles' loss at θ̂ (a diagnostic of the aggregator, not privatized)."""
        return float(np.mean([r.metrics[key] for r in replies]))


class NormRecorder(Wrapping):
    """A strategy's rounds unchanged (``inner``, default FedAvg: the same θ̂) that record every update's
    ‖θ_v − θ̂‖₂ per round.

    Used to choose the clip norm from a non-private run's training-side quantities.
    """

    def aggregate(self, replies: Sequence[Reply], start=None, round_index: int = 0) -> dict[str, np.ndarray]:
        base = flatten(start)
        self.norms.extend(float(np.linalg.norm(flatten(r.params) - base)) for r in replies)
        if self.inner is None:
            return super().aggregate(replies, start, round_index)
        return self.inner.aggregate(replies, start, round_index)
