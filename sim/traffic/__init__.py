"""AVs in any SUMO network: drivefed controllers drive chosen vTypes, SUMO everyone else (docs/networks.md).

- :mod:`sim.traffic.spec`: the ``[network]`` table (``NetworkSpec``);
- :mod:`sim.traffic.ring`: the single-lane ring of Sugiyama et al. (2008), built by netconvert;
- :mod:`sim.traffic.run`: one run, ``run_network(config, controllers=None) -> NetworkRun``
  (per-AV segments behind each leader, leader changes, collisions, traffic metrics);
- :mod:`sim.traffic.study`: ``python -m sim traffic``: every run of a config, traffic.json and figures.
"""
