"""SUMO testbed: leader profiles, linear-ACC followers (Eq. 1-2), per-vehicle datasets.

Public API (docs/ARCHITECTURE.md): ``sim.config.load_config``, ``sim.profiles.leader_speeds``,
``sim.controllers`` (``FollowerState``, ``Controller``, ``LinearACC``), ``sim.engine``
(``simulate``, ``Follower``, ``Trajectory``, ``SimulationError``), ``sim.recorder``, and
``python -m sim generate CONFIG...``. ``sim`` never imports ``federated``.
"""
