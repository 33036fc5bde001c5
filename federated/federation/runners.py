"""The federation runners by name: ``[federated] runner`` / ``make train RUNNER=…``.

Each entry loads its runner on first use, so the Flower extra is imported only when a
run asks for it. Every runner has the call and result of
:func:`federated.federation.inprocess.run_inprocess` plus ``setup=`` and ``mean=`` (what a
node needs to build its own client) and ``min_vehicles=`` (``[federated] min_vehicles``, the
quorum of a runner whose vehicles may fail to connect; in-process all always take part),
and applies the same ``check_reply``/``min_replies`` rules.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

from sim.config.experiment import ConfigError

from federated.config import FederatedConfig, TrainSetup
from federated.federation.builders import make_strategy
from federated.federation.client import VehicleClient
from federated.federation.inprocess import FederationResult, run_inprocess
from federated.model.kinds.gp_driver import GPDriverModel


def _inprocess():
    def run(clients, initial_params, strategy, rounds, *, round_timeout, progress, desc, setup, mean, min_vehicles):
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
#: setup, mean, min_vehicles)``
RUNNERS: dict[str, Callable[[], Callable[..., FederationResult]]] = {"inprocess": _inprocess, "flower": _flower}


def run_federation(
    runner: str, clients: Sequence[VehicleClient], template: GPDriverModel, fed: FederatedConfig, desc: str,
    setup: TrainSetup | None = None, mean: str = "zero",
) -> FederationResult:
    """Algorithm 1 on the named runner; every runner takes the same clients and strategy."""
    if runner not in RUNNERS:
        raise ConfigError(f"unknown runner {runner!r} (known: {', '.join(RUNNERS)})")
    run = RUNNERS[runner]()
    return run(clients, template.get_shared(), make_strategy(template, fed, len(clients)), fed.rounds,
               round_timeout=fed.round_timeout or None, progress=True, desc=desc, setup=setup, mean=mean,
               min_vehicles=fed.min_vehicles)
