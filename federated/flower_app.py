"""The Flower runner of ``[federated] runner = "flower"`` / ``make train RUNNER=flower``.

``run_flower(clients, initial_params, strategy, rounds, ...)`` runs Algorithm 1 with the
same vehicles and strategy as :func:`federated.runner.run_inprocess` on Flower (default:
its simulation engine; :mod:`federated.flower.federations` for real SuperLink/SuperNode
processes). The Flower App itself (ServerApp, ClientApp, its ``pyproject.toml`` for
``flwr run``) lives in :mod:`federated.flower`; docs/running-across-machines.md shows how
to run it across machines.
"""
from federated.flower.federations import ExistingSuperLink, LocalDeployment, Simulation
from federated.flower.launch import FlowerError
from federated.flower.runner import FlowerResult, run_flower

__all__ = ["ExistingSuperLink", "FlowerError", "FlowerResult", "LocalDeployment", "Simulation", "run_flower"]
