"""The federation runners by name: ``[federated] runner`` / ``make train RUNNER=…``.

Each entry loads its runner on first use, so the Flower extra is imported only when a
run asks for it. Every runner has the call and result of
:func:`federated.federation.inprocess.run_inprocess` plus ``setup=`` and ``method=`` (what a
node needs to build its own client: the experiment and the method's registry name),
``personalize=`` (the method whose personalization the vehicles run after the rounds, or None)
and ``min_vehicles=`` (``[federated] min_vehicles``, the quorum of a runner whose vehicles may
fail to connect; in-process all always take part), and applies the same
``check_reply``/``min_replies`` rules. A family that does not federate on Flower (its
``flower`` False) runs in-process whatever the runner.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

from sim.config.experiment import ConfigError

from federated.config import FederatedConfig, TrainSetup
from federated.federation.builders import make_strategy
from federated.federation.client import VehicleClient
from federated.federation.inprocess import FederationResult, run_inprocess


def _inprocess():
    def run(clients, initial_params, strategy, rounds, *, round_timeout, progress, desc, setup, method, personalize,
            min_vehicles):
        # min_vehicles (the Flower quorum) has nothing to do here: every client takes part
        return run_inprocess(clients, initial_params, strategy, rounds, round_timeout=round_timeout,
                             progress=progress, desc=desc)
    return run


def _flower():
    try:
        from federated.federation.flower.runner import run_flower
    except ImportError as exc:
        raise ConfigError(f"runner 'flower' is unavailable ({exc}); install the extra: pip install -e '.[flower]'") from None
    return run_flower


#: runner name -> loader returning ``run(clients, initial_params, strategy, rounds, *, round_timeout, progress, desc,
#: setup, method, personalize, min_vehicles)``
RUNNERS: dict[str, Callable[[], Callable[..., FederationResult]]] = {"inprocess": _inprocess, "flower": _flower}


def run_federation(
    runner: str, clients: Sequence[VehicleClient], template, fed: FederatedConfig, desc: str,
    setup: TrainSetup | None = None, method: str = "federated", personalize: str | None = None,
    spec=None,
) -> FederationResult:
    """Algorithm 1 of ``method`` (a registry name; its strategy from the method's sharing) on the named runner;
    every runner takes the same clients and strategy, for the rounds the clients' family needs."""
    if runner not in RUNNERS:
        raise ConfigError(f"unknown runner {runner!r} (known: {', '.join(RUNNERS)})")
    family = clients[0].family
    if not getattr(family, "flower", True):
        runner = "inprocess"
    if spec is None:  # ``spec``: the method's spec when it differs from the config's (a value chosen on folds)
        spec = setup.method(method) if setup is not None else None
    run = RUNNERS[runner]()
    strategy = make_strategy(template, fed, len(clients), spec)
    return run(clients, strategy.initial(template.get_shared()), strategy,
               family.rounds(fed.rounds), round_timeout=fed.round_timeout or None, progress=True, desc=desc,
               setup=setup, method=method, personalize=personalize, min_vehicles=fed.min_vehicles)
