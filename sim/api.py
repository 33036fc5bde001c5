"""The library surface of ``sim`` beyond its modules: one (vehicle, scenario) pair simulated in memory.

``python -m sim generate`` writes every pair of a config to CSV; :func:`run_scenario`
gives one pair's numbers as a :class:`~sim.sumo.trajectory.Trajectory` and writes nothing: the same
run (:func:`sim.datasets.sweep.pair_run`: the vehicle alone behind the leader, or its whole
``[platoons]`` entry; the pair's noise seed :func:`sim.datasets.pairs.pair_seed`) through the same
harness (:func:`sim.sumo.batch.run_batch`), so the numbers equal the CSV's to its rounding
(docs/library.md).
"""
from __future__ import annotations

from sim.config.experiment import ExperimentConfig
from sim.sumo.trajectory import Trajectory


def run_scenario(config: ExperimentConfig, vehicle: str, scenario: str, *, backend: str = "libsumo") -> Trajectory:
    """Simulate ``vehicle`` of ``config`` behind the leader profile ``scenario``, in memory.

    Returns the vehicle's trajectory (one follower, arrays (T, 1); SI units: s, m/s, m/s²,
    m), its predecessor as the leader: what ``<vehicle>__<scenario>.csv`` of ``python -m
    sim generate`` holds, to the CSV's rounding. ``scenario`` is any profile of the config
    (a pair the config does not list runs with the seed it would have). Raises
    :class:`~sim.sumo.engine.SimulationError` when SUMO fails or a vehicle collides.
    """
    from sim.sumo.batch import run_batch
    from sim.sumo.profiles import leader_speeds
    from sim.datasets.sweep import pair_run

    if config.recorded is not None:
        raise ValueError(f"{config.name} is an experiment on recorded data: its trajectories are the recordings, "
                         "nothing to simulate")
    if vehicle not in config.vehicles:
        raise KeyError(f"no vehicle {vehicle!r} in {config.name} (vehicles: {', '.join(config.vehicles)})")
    if scenario not in config.profiles:
        raise KeyError(f"no profile {scenario!r} in {config.name} (profiles: {', '.join(config.profiles)})")
    run = pair_run(config, vehicle, scenario, leader_speeds(config.profiles[scenario], config.step_length))
    # a batch of one run, seeded as sim.datasets.sweep.run_task seeds it (the first member's pair seed)
    traj = run_batch([run], step_length=config.step_length, backend=backend, seed=run.members[0].seed)[0]
    return traj.follower(vehicle)
