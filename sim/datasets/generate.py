"""Dataset generation: every (vehicle, scenario) pair of an experiment through SUMO.

Each pair is the scenario's leader profile with the vehicle alone behind it (or its
``[platoons]`` entry), driven by :class:`~sim.sumo.controllers.LinearACC` of its class (or
stepped by SUMO for a native class, :mod:`sim.sumo.native`), inserted at the equilibrium gap of
the initial speed. Its noise seed derives from the experiment seed and the two names, so
a pair's data do not depend on which other pairs run. Pairs run batched, many in one SUMO
instance (:mod:`sim.datasets.sweep`, :mod:`sim.sumo.batch`), each bit-identical to its own
:func:`sim.sumo.engine.simulate` run; the CSV numbers are the engine's, equal to SUMO's state
(checked every 10 steps and at each run's end: positions accumulate, so a divergence
persists until a check sees it).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

from sim.config.experiment import ExperimentConfig
from sim.config.tables import datasets_writer
from sim.datasets.pairs import Job, jobs, leader_profiles, manifest, pair_seed, sumo_version  # noqa: F401 (this module's API)

plan = jobs  # ``generate``'s own parameter is named ``jobs`` (worker processes)


def generate(cfg: ExperimentConfig, *, backend: str = "libsumo", out_root: Path | None = None,
             on_job_done: Callable[[Job], None] | None = None, jobs: int = 1, runner: str = "local") -> Path:
    """Simulate every pair of ``cfg`` and write ``<results>/<experiment>/data/`` atomically.

    The pairs run batched (:mod:`sim.datasets.sweep`, :mod:`sim.sumo.batch`: many runs in one SUMO
    instance, ``jobs`` processes or Ray); raises :class:`~sim.sumo.engine.SimulationError`
    naming the failed pairs. An experiment of another kind writes the datasets its table's
    room makes (:func:`sim.config.tables.datasets_writer`): a ``[recorded]`` one imports its files
    (:mod:`sim.recorded.importer`; no SUMO), one on a ``[network]`` runs it once and writes its AVs'
    stretches (:mod:`sim.traffic.datasets`).
    """
    writer = datasets_writer(cfg)
    if writer is not None:
        return writer(cfg, out_root)
    from sim.sumo.engine import SimulationError
    from sim.datasets.sweep import sweep

    by_file = {j.file_name: j for j in plan(cfg)}

    def done(batch) -> None:
        if on_job_done is not None:
            for files in batch.files:
                for name in files:
                    on_job_done(by_file[name])

    result = sweep([cfg], jobs=jobs, runner=runner, backend=backend, out_root=out_root, on_batch_done=done)[cfg.name]
    if isinstance(result, str):
        raise SimulationError(result)
    return result
