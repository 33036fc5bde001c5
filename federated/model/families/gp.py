"""The Gaussian-process family: the paper's GP driver model, its prior mean zero or linear, on a car's law.

``mean`` (the method's option): ``"zero"`` (the paper's literal model) or ``"linear"`` (the
``_mean`` methods: w₀ + wᵀz, the weights shared with the hyperparameters). On an experiment with
a calibrated prior (``[model] prior = "calibrated"``) every GP models the residual of its car's own
law (:class:`~federated.model.kinds.gp_driver.GPDriverModel` with a law prior mean); the law never
leaves the car. Trained by Algorithm 2's minibatch steps, a fleet batched as one computation
(:class:`~federated.model.families.protocol.Family`). After every GP method trained, the residual
scale c_r of each (method, car) is chosen on training files only (:meth:`GPFamily.finalize`,
:mod:`federated.model.selection.residual_scale`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from federated.model.families.protocol import Family
from federated.model.gp.gaussian_process import GPSpec
from federated.model.kinds.gp_driver import GPDriverModel
from federated.model.kinds.gp_mixture import GPMixture
from federated.model.kinds.physics_mean import LawMean
from federated.model.selection import residual_scale

MEANS = ("zero", "linear")
GP_KINDS = ("gp", "gp_physics")


@dataclass(frozen=True)
class GPOptions:
    """``mean``: the GP's own prior mean, ``"zero"`` or ``"linear"`` (its weights shared)."""

    mean: str = "zero"

    def __post_init__(self):
        if self.mean not in MEANS:
            raise ValueError(f"mean: must be one of {', '.join(MEANS)}, got {self.mean!r}")


class GPFamily(Family):
    """The GP driver model (see the module docstring)."""

    name = "gp"
    Options = GPOptions

    @property
    def law_prior(self) -> bool:
        """Whether the experiment's GPs have a law prior mean (recorded cars: each car's calibrated law, or none
        with ``[model] prior = "none"``)."""
        return getattr(self.setup, "prior", None) is not None

    def template(self, vehicle: str, data, step_length: float, law=None) -> GPDriverModel:
        """θ₀ and the layout every vehicle shares; under a calibrated prior the car's GP on the residual
        of ``law`` (its ``PhysicsDriverModel``; None: no law, a plain GP in that class)."""
        setup = self.setup
        spec = GPSpec(setup.features.dim, self.options.mean, setup.model.cond_cap)
        if not self.law_prior:
            return GPDriverModel(spec, setup.features)
        law = law if setup.calibrated_prior else None  # [model] prior = "none": every car's GP in that class, no law
        return GPDriverModel(spec, setup.features,
                             law_prior=LawMean(setup.features, None if law is None else law.vehicle_class, step_length))

    def pooled(self, clients) -> dict:
        """One GP on every vehicle's data; under a law prior on every car's residual (its data minus its own
        law), added to each car's law."""
        if not self.law_prior:
            return super().pooled(clients)
        first = clients[0]  # a client of federated.federation.client; its class makes the pooled one
        z = np.concatenate([c.z for c in clients])
        r = np.concatenate([c.t - c.model.law_mean(c.z) for c in clients])
        setup = self.setup
        blank = GPDriverModel(GPSpec(setup.features.dim, self.options.mean, setup.model.cond_cap), setup.features,
                              law_prior=LawMean(setup.features, None, first.model.prior.step_length))
        pooled = type(first)("pooled", blank, z, r, first.settings, self).train_local(setup.fed.rounds)
        return {c.vehicle: pooled.with_law(c.model.law) for c in clients}

    @staticmethod
    def from_payload(payload: dict):
        """A GP driver model's file back to it (or APFL's mix of two, :class:`GPMixture`)."""
        if payload["kind"] == GPMixture.kind:
            return GPMixture.from_payload(payload, GPDriverModel.from_payload)
        return GPDriverModel.from_payload(payload)

    @staticmethod
    def finalize(models: dict, trainer) -> dict | None:
        """On a recorded experiment: c_r of every physics-mean GP of ``models`` ({method: {car: model}}, set in
        place), chosen on the cars' training files (:func:`choose_scales`), and every physics-mean GP's predictive
        variance set to ``[model] residual_variance``; returns metrics.json's ``residual_scale`` and
        ``residual_scale_folds`` (None on a simulated experiment)."""
        setup = trainer.setup
        if setup.prior is None:
            return None
        scales, tables = choose_scales(models, trainer.data, setup.prior) if setup.calibrated_prior else ({}, {})
        for per_car in models.values():
            for m in per_car.values():
                if m.kind == "gp_physics":
                    m.residual_variance = setup.prior.residual_variance
        return {"residual_scale": scales, "residual_scale_folds": tables}


def choose_scales(models: dict, data, prior) -> tuple[dict, dict]:
    """Set c_r on every physics-mean GP of ``models`` ({method: {car: model}}, in place), chosen on the cars'
    training files (``prior``: the ``[model]`` residual-scale settings); returns ({method: {car: c_r}},
    {method: {car: {c_r: fold scores}}})."""
    chosen, tables = {}, {}
    gp_methods = [m for m, per_car in models.items() if all(x.kind == "gp_physics" for x in per_car.values())]
    by_car: dict[str, dict] = {}  # car → method → its fold table, every method of a car rolled out together
    if isinstance(prior.residual_scale, str):
        for car in dict.fromkeys(car for m in gp_methods for car in models[m]):
            members = {m: models[m][car] for m in gp_methods if car in models[m]}
            by_car[car] = residual_scale.scale_tables(members, data.vehicles[car], data.step_length,
                                                      prior.residual_scales)
    for method in gp_methods:
        per_car = models[method]
        if isinstance(prior.residual_scale, str):
            tab = {car: by_car[car][method] for car in per_car}
            tables[method] = {car: {f"{c:g}": s for c, s in t.items()} for car, t in tab.items()}
            scales = residual_scale.choose(tab, prior.residual_scale)
        else:
            scales = {car: float(prior.residual_scale) for car in per_car}
        models[method] = {car: m.with_law(m.law, scales[car]) for car, m in per_car.items()}
        chosen[method] = scales
    return chosen, tables
