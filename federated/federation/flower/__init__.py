"""drivefed on Flower (``flwr`` 1.42, Message API): the same vehicles and FedAvg across processes.

| module | holds |
| --- | --- |
| ``app/pyproject.toml`` | the Flower App manifest ``flwr run`` bundles (components, run-config defaults) |
| ``server_app`` | the ServerApp: identify the fleet, S rounds, personalization, result file |
| ``client_app`` | the ClientApp: one vehicle per node, wrapping ``VehicleClient`` |
| ``strategy`` | ``FleetFedAvg``: Flower ``Strategy`` whose aggregation and fault rules are ours |
| ``records`` | message contents ↔ ``Reply`` (parameters, N_v, scalar metrics; nothing else) |
| ``run_config`` | the run config the coordinator hands the run |
| ``grid`` | ``PollingGrid``: reply polling every 0.1 s instead of Flower's 3 s |
| ``federations`` | simulation engine, local SuperLink + SuperNodes, or an existing SuperLink |
| ``launch`` | starting ``flower-superlink``/``flower-supernode``, ``flwr run``/``log``/``ls`` |
| ``processes`` | process sets: tagged sessions, readiness waits, stop everything |
| ``tls`` | CA, SuperLink certificate and SuperNode key pairs (``cryptography``), a certificate folder |
| ``deploy`` | ``SecureLocalDeployment`` (TLS + SuperNode authentication), key registration, multi-machine commands |
| ``runner`` | ``run_flower``: the coordinator side, same call and result as ``run_inprocess`` |
| ``__main__`` | ``python -m federated flower run|local|secure-local|certs CONFIG``: the federation alone (coordinator needs no data) |

Importing it needs the ``flower`` extra (``pip install -e '.[flower]'``).
"""
