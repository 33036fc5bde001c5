"""What a driver-model family provides: the door a new model kind comes in by (docs/extending.md).

A *family* makes each vehicle's trainable model (a *learner*) and says how learners train;
the pipeline, the federation (in-process and on Flower), scoring, replay and the report do
the rest and never name a family. A method (``federated.registry.MethodSpec``) is a family
× a sharing × a personalization; the family is instantiated once per method options and
experiment, ``family_class(options, setup)``.

A **learner** (one vehicle's model, what :func:`Family.template` returns) is a driver model
(:class:`federated.model.driver_model.DriverModel`: ``kind``, ``features``, ``predict_dist``,
``accel_command``, ``to_payload``) that also holds the parameters the federation shares:

- ``get_shared() -> {name: float64 array}`` (copies) and ``set_shared(params)``;
- ``param_bounds() -> {name: (lo, hi)}``: the plausible box a reply must lie in;
- ``condition(z, t)``: fix what its predictions use of the vehicle's own data (a GP's
  conditioning set; a parametric model may keep nothing).

A **family** (a subclass of :class:`Family`, which gives the minibatch-SGD defaults) provides:

- ``name``, ``Options`` (a frozen dataclass: the keys a ``[methods.<name>]`` table may set, with
  defaults), ``problem()`` (why the family cannot run on the experiment, checked at load);
- ``template(vehicle, data, step_length, law)``: the vehicle's learner at θ₀ (``data`` its
  ``federated.data.VehicleData``, ``law`` its calibrated Eq. 1-2 law when the experiment has one);
- ``train(models, zs, ts, steps, sgd, seeds, names, anchors=None, weight=0.0)``: ``steps``
  local steps of every model on its own standardised (z, t), in place, one batched computation
  where it can; with ``anchors`` the objective gains ``weight·‖θ − anchor‖²`` (Eq. 8's
  penalty, FedProx's proximal term with weight μ/2); returns each model's step losses (empty
  lists for a one-shot fit: the round then reports its ``losses`` after the update);
- ``losses(models, zs, ts, cap, names)``: each model's loss on its data (a round's loss at θ̂);
- ``rounds(rounds)``: how many federated rounds it needs (a one-shot fit: 1);
- ``pooled(clients)``: the pooled baseline, ``{vehicle: model}`` (default: one learner trained on
  every vehicle's data);
- ``finalize(models, trainer)`` (optional): choices made on training data after every method
  of the family trained (the GP's residual scale), returning records for metrics.json;
- ``fit_method(spec, trainer, outcome)`` (optional): a training of its own instead of the
  generic local / pooled / strategy path (a method built from other methods' results);
- ``flower``: False when its federation must run in the coordinator (in-process) on Flower too;
- ``choose_weight(clients, params)`` (optional): Eq. 8's weight chosen on training folds
  (``eq8`` with ``omega = "folds"``), returning (weight, record);
- ``from_payload(payload)``: a model file's content back to a model (its kinds are
  registered with the family, ``federated.registry.register_family``).

Standardised (z, t): the feature spec's fixed standardisation of the training pairs
(``federated.model.features``), the arrays a client holds.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from federated.model.gp.batched_training import evaluation_losses, sgd_steps_batched


@dataclass(frozen=True)
class NoOptions:
    """A family, strategy or personalization without keys of its own."""


class Family:
    """The base of every family: its name, options and the defaults of a family whose learners train by
    minibatch SGD on a differentiable loss (a family that trains otherwise overrides ``train`` and ``losses``).

    A learner of such a family provides, beside the learner protocol, ``loss(params, z, t)``
    (a torch scalar from ``{name: torch tensor}``) and ``train_box()`` (the box every step
    projects onto); Algorithm 2's steps (``federated.model.gp.training``, Adam or SGD, seeded
    minibatches) then train it, fleet-batched for GPs. Subclasses set ``name``, ``Options`` and
    ``template`` (and ``from_payload``).
    """

    name: ClassVar[str] = ""
    Options: ClassVar[type] = NoOptions
    #: metrics.json key of the family's own records (choose_weight), None: the family's name
    record_key: ClassVar[str | None] = None
    #: whether its federation runs on Flower when ``[federated] runner = "flower"`` (else in-process)
    flower: ClassVar[bool] = True

    def __init__(self, options: Any = None, setup: Any = None):
        self.options = options if options is not None else self.Options()
        self.setup = setup

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.options})"

    def __eq__(self, other) -> bool:
        return type(other) is type(self) and other.options == self.options and other.setup is self.setup

    def __hash__(self) -> int:
        return hash((type(self), self.options, id(self.setup)))

    def problem(self) -> str | None:
        """Why the family cannot run on ``self.setup``'s experiment (None: it can)."""
        return None

    def rounds(self, rounds: int) -> int:
        return rounds

    def train(self, models, zs, ts, steps, sgd, seeds, names, anchors=None, weight=0.0) -> list:
        return sgd_steps_batched(models, zs, ts, steps, sgd, seeds, anchors=anchors, omega=weight, names=names)

    def losses(self, models, zs, ts, cap, names) -> list[float]:
        return evaluation_losses(models, zs, ts, cap, names=names)

    def pooled(self, clients) -> dict:
        """The pooled baseline: one learner trained on every client's data (the federation's schedule), shared by
        all of them. ``clients``: ``federated.federation.client.VehicleClient`` s (their class makes the pooled one)."""
        first = clients[0]
        z = np.concatenate([c.z for c in clients])
        t = np.concatenate([c.t for c in clients])
        pooled = type(first)("pooled", first.model, z, t, first.settings, self).train_local(self.setup.fed.rounds)
        return {c.vehicle: pooled for c in clients}
