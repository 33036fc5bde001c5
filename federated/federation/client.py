"""A vehicle: its own data, local training (Alg. 2), personalization (Eq. 8), for any model family.

Everything a vehicle sends is a :class:`Reply`: its name, the shared-parameter record
(copies, float64, the names and shapes the model declares), its example count N_v and a
few scalar metrics. No data array ever leaves a vehicle; the data stays in the client.

How a client's model trains is its family's (``federated.model.families``: ``train`` and
``losses``); a strategy (``federated.federation.strategy``) says from where and with what
penalty, a personalization what the vehicle keeps.
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from federated import registry
from federated.config import FederatedConfig
from federated.model.gp.training import SGDSettings, stream_seed


@dataclass(frozen=True)
class Reply:
    """What one vehicle sends back after a round: parameters and a count, nothing else."""

    vehicle: str
    params: dict[str, np.ndarray]
    num_examples: int
    metrics: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ClientSettings:
    """Per-vehicle training settings: U local steps, optimiser, personalization (ω, steps); the defaults are
    ``[federated]``'s (:class:`federated.config.FederatedConfig`)."""

    local_steps: int = FederatedConfig.local_steps
    sgd: SGDSettings = SGDSettings()
    personalization_steps: int = FederatedConfig.personalization_steps
    omega: float = FederatedConfig.omega
    eval_cap: int = 256  # points of the fixed subset the round loss is evaluated on
    seed: int = FederatedConfig.seed


class VehicleClient:
    """One vehicle holding standardised training data ``z`` (n, d), ``t`` (n,).

    ``model`` is a template (its structure and initial parameters θ₀); every call trains a
    fresh deep copy of it, so one template can serve several clients, and what a strategy
    keeps on the vehicle between rounds lives in the state it is handed, not in the client.
    ``family``: the model's family (``federated.model.families``; default: the registered family
    of the model's kind); ``data``: the vehicle's own datasets (``federated.data.VehicleData``), for
    a family that fits on trajectories rather than on (z, t).
    """

    def __init__(self, vehicle: str, model, z: np.ndarray, t: np.ndarray, settings: ClientSettings,
                 family=None, data=None):
        z = np.asarray(z, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        if z.ndim != 2 or t.ndim != 1 or len(z) != len(t) or len(t) == 0:
            raise ValueError(f"vehicle {vehicle}: need z (n, d) and t (n,) with n > 0, got {z.shape} and {t.shape}")
        self.vehicle = vehicle
        self.model = copy.deepcopy(model)
        self.z = z
        self.t = t
        self.settings = settings
        self.family = family if family is not None else registry.family_of_kind(model.kind)()
        self.data = data

    @property
    def num_examples(self) -> int:
        return int(len(self.t))

    def _seed(self, round_index: int, phase: str) -> int:
        return stream_seed(self.settings.seed, self.vehicle, round_index, phase)

    def fit(self, global_params: dict[str, np.ndarray], round_index: int, proximal: float = 0.0) -> Reply:
        """Start from θ̂, run U local minibatch steps (``proximal`` > 0: with the penalty
        ``proximal``·‖θ − θ̂‖²), return the parameters and N_v."""
        return _fit_together([self], global_params, round_index, proximal)[0]

    def train_local(self, rounds: int, initial: dict[str, np.ndarray] | None = None):
        """The ``local`` baseline: Alg. 2 on own data only, same schedule as the federation.

        ``rounds`` blocks of U steps (optimiser restarted each block, the same minibatch
        seeds as :meth:`fit`), so a one-vehicle federation reproduces it exactly and any
        difference between methods comes from sharing alone. Returns a conditioned model.
        """
        return train_local_many([self], rounds, initial)[0]

    def personalize(self, global_params: dict[str, np.ndarray]):
        """Eq. 8 (sign corrected): from θ̂ minimise L(θ) + ω‖θ − θ̂‖² on own data.

        Runs ``personalization_steps`` minibatch steps; returns a model conditioned on the
        vehicle's own data.
        """
        return personalize_many([self], global_params)[0]

    def conditioned(self, params: dict[str, np.ndarray]):
        """A model with the given parameters that predicts from this vehicle's own data."""
        model = copy.deepcopy(self.model)
        model.set_shared(params)
        model.condition(self.z, self.t)
        return model

    def steps(self, models: Sequence, steps: int, seeds: Sequence[int], anchors=None, weight: float = 0.0) -> list:
        """``steps`` of the family's training on this client's data for each of ``models`` (see :func:`train_together`)."""
        return train_together([self] * len(models), models, steps, seeds, anchors, weight)


# -- a fleet at once --------------------------------------------------------------------------
# The methods above are these functions of one client. Of many clients, the local steps of
# all vehicles with the same settings run as one batched computation
# (federated.model.gp.batched_training), each vehicle's result its own but for rounding.


def by_settings(clients: Sequence[VehicleClient]) -> list[list[int]]:
    """Positions of the clients, grouped by equal family and settings (one batched computation each)."""
    groups: dict[tuple, list[int]] = {}
    for i, client in enumerate(clients):
        groups.setdefault((client.family, client.settings), []).append(i)
    return list(groups.values())


def train_together(clients: Sequence[VehicleClient], models: Sequence, steps: int, seeds: Sequence[int],
                   anchors=None, weight: float = 0.0) -> list:
    """The family's ``train`` of ``models[i]`` on ``clients[i]``'s data (clients of one family and settings),
    in place: ``steps`` steps, minibatch seeds ``seeds``, the penalty ``weight``·‖θ − anchors[i]‖² with anchors."""
    first = clients[0]
    return first.family.train(models, [c.z for c in clients], [c.t for c in clients], steps, first.settings.sgd, seeds,
                              [c.vehicle for c in clients], anchors=anchors, weight=weight)


def _started(clients: Sequence[VehicleClient], params: dict[str, np.ndarray] | None) -> list:
    """A fresh copy of every client's template, at ``params`` if given."""
    models = [copy.deepcopy(c.model) for c in clients]
    if params is not None:
        for model in models:
            model.set_shared(params)
    return models


def _fit_together(clients: Sequence[VehicleClient], global_params: dict[str, np.ndarray], round_index: int,
                  proximal: float = 0.0) -> list[Reply]:
    """:meth:`VehicleClient.fit` of clients of one family and settings, as one computation (raises on any failure)."""
    first = clients[0]
    names = [c.vehicle for c in clients]
    models = _started(clients, global_params)
    at_global = first.family.losses(models, [c.z for c in clients], [c.t for c in clients], first.settings.eval_cap,
                                    names)
    anchors = [global_params] * len(clients) if proximal else None
    losses = train_together(clients, models, first.settings.local_steps, [c._seed(round_index, "fit") for c in clients],
                            anchors, proximal)
    if not all(len(loss) for loss in losses):  # a one-shot fit has no step losses: its loss after the update
        after = first.family.losses(models, [c.z for c in clients], [c.t for c in clients], first.settings.eval_cap,
                                    names)
        losses = [loss if len(loss) else [a] for loss, a in zip(losses, after)]
    return [
        Reply(
            vehicle=c.vehicle,
            params={k: np.array(v, dtype=np.float64, copy=True) for k, v in model.get_shared().items()},
            num_examples=c.num_examples,
            metrics={"loss_at_global": loss_at_global, "train_loss": float(np.mean(loss))},
        )
        for c, model, loss_at_global, loss in zip(clients, models, at_global, losses)
    ]


def fit_many(clients: Sequence[VehicleClient], global_params: dict[str, np.ndarray],
             round_index: int, proximal: float = 0.0) -> list[Reply | Exception]:
    """:meth:`VehicleClient.fit` of every client, their local steps as one computation.

    ``proximal``: the weight of ‖θ − θ̂‖² in every local objective (0: plain local steps).
    Returns, per client, its reply or the exception its own ``fit`` raises. A failing vehicle
    does not take the others down: when a batched computation fails, each of its vehicles
    is run alone (the same kernel, V = 1), so every vehicle's outcome is what its ``fit``
    gives (the others' replies but for rounding).
    """
    out: list[Reply | Exception | None] = [None] * len(clients)
    for members in by_settings(clients):
        group = [clients[i] for i in members]
        try:
            replies = _fit_together(group, global_params, round_index, proximal)
        except Exception:
            replies = []
            for client in group:
                try:
                    replies.append(_fit_together([client], global_params, round_index, proximal)[0])
                except Exception as exc:  # this vehicle's own failure, reported as its fit raises it
                    replies.append(exc)
        for i, reply in zip(members, replies):
            out[i] = reply
    return out


def train_local_many(clients: Sequence[VehicleClient], rounds: int,
                     initial: dict[str, np.ndarray] | None = None) -> list:
    """:meth:`VehicleClient.train_local` of every client (its rounds of U steps batched over the clients)."""
    out: list = [None] * len(clients)
    for members in by_settings(clients):
        group = [clients[i] for i in members]
        models = _started(group, initial)
        for r in range(group[0].family.rounds(rounds)):
            train_together(group, models, group[0].settings.local_steps, [c._seed(r, "fit") for c in group])
        for i, client, model in zip(members, group, models):
            model.condition(client.z, client.t)
            out[i] = model
    return out


def personalize_many(clients: Sequence[VehicleClient], global_params: dict[str, np.ndarray],
                     weight: float | None = None) -> list:
    """:meth:`VehicleClient.personalize` of every client from the same θ̂ (its steps batched over the clients);
    ``weight``: Eq. 8's ω (default each client's ``settings.omega``)."""
    out: list = [None] * len(clients)
    for members in by_settings(clients):
        group = [clients[i] for i in members]
        settings = group[0].settings
        models = _started(group, global_params)
        train_together(group, models, settings.personalization_steps, [c._seed(0, "personalize") for c in group],
                       [global_params] * len(group), settings.omega if weight is None else weight)
        for i, client, model in zip(members, group, models):
            model.condition(client.z, client.t)
            out[i] = model
    return out


def personalized_models(clients: Sequence[VehicleClient], global_params: dict[str, np.ndarray],
                        done: dict[str, dict[str, np.ndarray]] | None = None) -> dict[str, object]:
    """{vehicle: personalized model}: a vehicle in ``done`` (θ_personal a node already trained
    on its own data, as Flower returns) conditioned on it; every other one personalized here,
    all of them in one :func:`personalize_many`."""
    done = done or {}
    rest = [c for c in clients if c.vehicle not in done]
    ran = dict(zip([c.vehicle for c in rest], personalize_many(rest, global_params)))
    return {c.vehicle: c.conditioned(done[c.vehicle]) if c.vehicle in done else ran[c.vehicle] for c in clients}
