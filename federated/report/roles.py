"""The method table as the report reads it, and the role each method plays in it.

No report section, figure or page names a method: each reads the experiment's method table
and derives what it needs from the :class:`~federated.registry.MethodSpec`. The table
(:class:`ReportMethods`) is ``setup.table`` at training time (:meth:`ReportMethods.of_setup`);
read back from a results folder (:meth:`ReportMethods.of_metrics`) it is the registry's,
overlaid with the specs metrics.json ``settings.methods`` records (an experiment with
``[methods]`` or ``[plugins]``). A method the results name but no table holds (a user's
plug-in not loaded while an old results folder is read) is *unregistered*: it is in every
table, drawn in the neutral style, and plays no role.

- The role of a method (:class:`Role`) is its sharing and personalization: the vehicle's own
  data (sharing ``local``), every vehicle's raw data (``pooled``), a federated strategy
  without personalization, or a personalization.
- The method of a role *of* another (:meth:`ReportMethods.of`): the same family, that role, and
  options the other has too (every one of the candidate's, the same value); of several, the
  one that shares the most, then the first in table order. ``personalized_mean``'s local is
  ``local_mean``, ``personalized_calibrated``'s (ω on folds) is ``calibrated``.
- The experiment's *learned* methods: ``[model] methods`` (metrics.json ``settings.model.methods``);
  on recorded data beside them its *baseline law* (``[model] prior`` when it names a method,
  else :data:`federated.registry.RECORDED_BASELINE`) and the methods its ``[model]`` flags add
  (:data:`federated.registry.FLAG_METHODS`).
- The paper's family: the family of the registry's default methods (the paper's GP), whose
  personalized, federated, pooled and local methods the paper's claims are about.
"""
from __future__ import annotations

import enum
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from federated import registry


class Role(enum.Enum):
    """What a method shares: its sharing and personalization (:func:`role_of`)."""

    LOCAL = enum.auto()  # the vehicle's own data only
    POOLED = enum.auto()  # one model on every vehicle's raw data
    FEDERATED = enum.auto()  # a federated strategy's global parameters, not personalized
    PERSONALIZED = enum.auto()  # a personalization of a strategy's global parameters


def role_of(spec: registry.MethodSpec) -> Role:
    if spec.personalization != registry.NONE:
        return Role.PERSONALIZED
    if spec.sharing == registry.LOCAL:
        return Role.LOCAL
    if spec.sharing == registry.POOLED:
        return Role.POOLED
    return Role.FEDERATED


def _shared_options(spec: registry.MethodSpec, other: registry.MethodSpec) -> int | None:
    """How many options ``spec`` has that ``other`` has too with the same value; None when ``spec`` has one
    ``other`` has not."""
    if any(k not in other.options or other.options[k] != v for k, v in spec.options.items()):
        return None
    return len(spec.options)


@dataclass(frozen=True)
class ReportMethods:
    """The method table of one experiment (or of a page of them), and what the report derives from it.

    ``specs``: every known method in table order; ``learned``: the experiment's ``[model] methods``;
    ``baseline``: its baseline law (recorded experiments, else None); ``flagged``: the methods its
    ``[model]`` flags added (recorded experiments).
    """

    specs: Mapping[str, registry.MethodSpec] = field(default_factory=registry.methods)
    learned: tuple[str, ...] = ()
    baseline: str | None = None
    flagged: tuple[str, ...] = ()

    # -- building the table ----------------------------------------------------------------------

    @classmethod
    def of_setup(cls, setup) -> ReportMethods:
        """The table of a :class:`federated.config.TrainSetup` (training time: its plug-ins are loaded)."""
        flagged = ()
        if setup.prior is not None:
            flagged = tuple(m for flag, added in registry.FLAG_METHODS.items() if getattr(setup.prior, flag) for m in added)
        return cls(dict(setup.table), tuple(setup.model.methods), setup.prior_method if setup.prior is not None else None,
                   flagged)

    @classmethod
    def of_metrics(cls, metrics: Mapping) -> ReportMethods:
        """The table of a results folder's metrics.json: the registry's, with the specs it records."""
        specs = registry.methods()
        settings = metrics.get("settings") or {}
        for name, rec in (settings.get("methods") or {}).items():
            specs[name] = registry.MethodSpec(name, rec["family"], rec["sharing"], rec.get("personalization", registry.NONE),
                                              dict(rec.get("options") or {}))
        learned = tuple((settings.get("model") or {}).get("methods") or ())
        baseline, flagged = None, ()
        prior = settings.get("prior")
        if prior is not None or "recorded" in metrics:
            prior = prior or {}
            named = prior.get("prior")
            baseline = named if named in specs else registry.RECORDED_BASELINE
            flagged = tuple(m for flag, added in registry.FLAG_METHODS.items() if prior.get(flag) for m in added)
        return cls(specs, learned, baseline, flagged)

    @classmethod
    def recorded(cls) -> ReportMethods:
        """The registry's table for a recorded experiment of its defaults (baseline
        :data:`~federated.registry.RECORDED_BASELINE`): what a figure of recorded data reads when it is given none."""
        return cls(baseline=registry.RECORDED_BASELINE)

    @classmethod
    def of_pages(cls, tables: Iterable[ReportMethods]) -> ReportMethods:
        """One table over several experiments (the results page): every spec any of them knows."""
        specs = registry.methods()
        for table in tables:
            specs.update({n: s for n, s in table.specs.items() if n not in specs})
        return cls(specs)

    # -- one method ------------------------------------------------------------------------------

    def spec(self, name: str) -> registry.MethodSpec | None:
        """The spec of ``name``, None for an unregistered method."""
        return self.specs.get(name)

    def role(self, name: str) -> Role | None:
        spec = self.spec(name)
        return None if spec is None else role_of(spec)

    def family(self, name: str) -> str | None:
        spec = self.spec(name)
        return None if spec is None else spec.family

    def of(self, name: str, role: Role, family: str | None = None) -> str | None:
        """The method of ``role`` of ``name``'s family (or ``family``) whose options ``name`` has too, the one
        sharing the most, first in table order (module docstring); None when there is none."""
        spec = self.spec(name)
        if spec is None:
            return None
        family = spec.family if family is None else family
        best, most = None, -1
        for other in self.specs.values():
            if other.family != family or role_of(other) is not role:
                continue
            shared = _shared_options(other, spec)
            if shared is not None and shared > most:
                best, most = other.name, shared
        return best

    def built_on(self, local: str, role: Role) -> list[str]:
        """The methods of ``role`` whose local method (:meth:`of`) is ``local``, in table order: what sharing adds
        to it (``calibrated``'s federated method is ``federated_calibrated``)."""
        return [m for m in self.specs if self.role(m) is role and self.of(m, Role.LOCAL) == local]

    def fleet_model_of(self, name: str) -> str | None:
        """The one model of every vehicle beside ``name``: its pooled method, or, for a family without one,
        its federated method (the fleet's global parameters)."""
        return self.of(name, Role.POOLED) or self.of(name, Role.FEDERATED)

    # -- lists of methods ------------------------------------------------------------------------

    def order(self, names: Iterable[str]) -> list[str]:
        """``names`` in table order, unregistered ones after them, sorted."""
        names = set(names)
        return [m for m in self.specs if m in names] + sorted(m for m in names if m not in self.specs)

    def having(self, names: Iterable[str], role: Role, family: str | None = None) -> list[str]:
        """Those of ``names`` (their order kept) that play ``role`` (and are of ``family``)."""
        return [m for m in names if self.role(m) is role and (family is None or self.family(m) == family)]

    def learned_among(self, present: Iterable[str]) -> list[str]:
        """The learned methods of ``present``, in table order; when the results do not say which those are
        (no ``settings.model.methods``), every one but the baseline law and the flags' methods."""
        names = self.order(present)
        if self.learned:
            return [m for m in names if m in set(self.learned)]
        return [m for m in names if m != self.baseline and m not in self.flagged]

    def learned_first(self, names: Iterable[str]) -> list[str]:
        """``names`` in table order, the experiment's learned methods first."""
        names = self.order(names)
        learned = set(self.learned)
        return [m for m in names if m in learned] + [m for m in names if m not in learned]

    @property
    def paper_family(self) -> str:
        """The family of the registry's default methods: the paper's GP."""
        return registry.method(registry.DEFAULT_METHODS[0]).family

    @property
    def learned_families(self) -> list[str]:
        """The families of the learned methods, in the order they first appear."""
        return list(dict.fromkeys(s.family for m in self.learned if (s := self.spec(m)) is not None))

    @property
    def setting_methods(self) -> tuple[str, ...]:
        """The methods that know a car's headway setting (``setting_law = true``): the law per setting, then the
        GP on its residual."""
        return registry.FLAG_METHODS["setting_law"]

    def reference_local(self, present: Iterable[str]) -> str | None:
        """The paper family's first local method in table order among ``present``: the baseline the paper's
        "with sharing, every vehicle at most its local" is about."""
        return next(iter(self.having(self.order(present), Role.LOCAL, self.paper_family)), None)

    def firsts(self, present: Iterable[str]) -> list[str]:
        """The paper family's first method of each role among ``present`` (local, pooled, federated,
        personalized; each the first in table order)."""
        ours = [m for m in self.order(present) if self.family(m) == self.paper_family]
        return [m for role in Role if (m := next(iter(self.having(ours, role)), None)) is not None]

    def headline(self, present: Iterable[str]) -> list[str]:
        """The paper family's methods of ``present`` a compact table shows: :meth:`firsts`, then its other
        personalized ones."""
        shown = self.firsts(present)
        ours = [m for m in self.order(present) if self.family(m) == self.paper_family]
        return shown + [m for m in self.having(ours, Role.PERSONALIZED) if m not in shown]

    def family_methods(self, name: str, present: Iterable[str]) -> list[str]:
        """The methods of ``present`` of ``name``'s family, in table order."""
        family = self.family(name)
        return [m for m in self.order(present) if family is not None and self.family(m) == family]


def methods_of(metrics: Mapping) -> ReportMethods:
    """:meth:`ReportMethods.of_metrics` (what a function given only metrics.json reads)."""
    return ReportMethods.of_metrics(metrics)
