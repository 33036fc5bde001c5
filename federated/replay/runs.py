"""Many replay runs in few SUMO sessions: every learned follower of a batch stepped as one controller.

A replay drives hundreds of independent runs (each method's model of each vehicle behind
each test leader, each recorded window, each platoon of copies). Alone, each is one SUMO
session and one controller call a step. :func:`drive_all` puts up to
:data:`PLATOONS_PER_SESSION` of them side by side in one session
(:func:`sim.sumo.engine.simulate_platoons`), and all their learned models in one
:class:`~federated.replay.learned_controller.LearnedFleet`, so a step costs one stacked GP
product instead of one per run. Each run's numbers are those it gets alone.

A session that fails (a runaway model: non-finite or impossible commands, a vehicle off the
road) is rerun one run at a time, as before batching, so the failure is pinned on its run
and reported in the same words. A run that collided is rerun alone too (:func:`_collided`):
its motion is the batch's, but SUMO's count of collision onsets is that of a session of its own.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.sumo.controllers import Controller
from sim.stability import platoon_stability
from sim.sumo.engine import Follower, Platoon, SimulationError, Trajectory, simulate, simulate_platoons

from federated.records import not_run
from federated.replay.learned_controller import LearnedController, LearnedFleet
from federated.replay.wreck import WreckStop

PLATOONS_PER_SESSION = 400  # runs in one SUMO session (its record arrays: 4 × steps × ~2·this floats)
RUN_ERRORS = (SimulationError, FloatingPointError)


@dataclass(frozen=True)
class Drive:
    """One replay run: ``followers`` vehicles behind ``leader`` (m/s at t_k = k·dt), all driven
    by ``model`` (a learned driver model, batched with the others) or each by a controller
    that ``law()`` makes (e.g. Eq. 1-2 through LinearACC). The followers are named
    ``name`` (one) or ``p1``..``pN``; they start at ``initial_gap`` (m), ``initial_speed``
    (m/s, None: the leader's) and ``initial_accel`` (m/s²); ``initial_gap`` None: the
    controller's equilibrium gap there. A collided follower stops
    (:class:`~federated.replay.wreck.WreckStop`)."""

    leader: np.ndarray
    name: str
    initial_gap: float | None
    model: Any = None
    law: Callable[[], Controller] | None = None
    initial_speed: float | None = None
    initial_accel: float = 0.0
    followers: int = 1

    def names(self) -> list[str]:
        return [self.name] if self.followers == 1 else [f"p{i + 1}" for i in range(self.followers)]

    def alone(self, dt: float, seed: int) -> Trajectory:
        """This run in a session of its own (the engine's single-platoon path)."""
        controller = self.law() if self.model is None else LearnedController(self.model)
        return simulate(self.leader, self._followers(WreckStop(controller)), step_length=dt, seed=seed,
                        on_collision="record")

    def _followers(self, controller) -> list[Follower]:
        return [Follower(name, controller, initial_gap=self.initial_gap, initial_speed=self.initial_speed,
                         initial_accel=self.initial_accel) for name in self.names()]


def drive_all(drives: Sequence[Drive], dt: float, seed: int = 0, done: Callable[[int], None] | None = None
              ) -> list[Trajectory | Exception]:
    """Every drive's trajectory, or the error (SimulationError, FloatingPointError) it ran into
    alone; ``done(n)`` is called as runs finish."""
    # sessions of runs of about one length: a shorter run's leader holds its speed to the session's end
    order = sorted(range(len(drives)), key=lambda i: len(drives[i].leader))
    out: list[Trajectory | Exception | None] = [None] * len(drives)
    for start in range(0, len(order), PLATOONS_PER_SESSION):
        chunk = order[start:start + PLATOONS_PER_SESSION]
        try:
            results: list = _session([drives[i] for i in chunk], dt, seed)
        except RUN_ERRORS:
            results = [None] * len(chunk)
        for i, result in zip(chunk, results):
            if result is None or _collided(result):
                try:
                    result = drives[i].alone(dt, seed)
                except RUN_ERRORS as exc:
                    result = exc
            out[i] = result
        if done is not None:
            done(len(chunk))
    return out


def platoon_verdicts(drives: Sequence[Drive], dt: float, seed: int, measure_from: int, tolerance: float,
                     done: Callable[[int], None] | None = None) -> list[dict]:
    """The string-stability entry of each platoon drive (:func:`sim.stability.platoon_stability` from
    ``measure_from``, as a dict), or :func:`federated.records.not_run` of the error of a platoon that did not
    complete."""
    return [not_run(str(traj)) if isinstance(traj, Exception)
            else platoon_stability(traj, measure_from, tolerance).as_dict()
            for traj in drive_all(drives, dt, seed, done)]


def _collided(traj: Trajectory) -> bool:
    """Whether a follower ran into the vehicle ahead. SUMO's collision reports (the onsets a
    run counts) depend on the rest of the network: its checks run lane by lane as vehicles
    move, so a run that collided beside others reports a different pattern than alone.
    Such a run is driven again in a session of its own; its motion is the same either way."""
    return bool(traj.collisions) or bool((traj.gap < 0.0).any())


def _session(drives: Sequence[Drive], dt: float, seed: int) -> list[Trajectory]:
    """The drives side by side in one SUMO session: one LearnedFleet (wrapped in one WreckStop)
    drives every learned follower, each law run its own controller."""
    learned = [d for d in drives if d.model is not None]
    fleet = WreckStop(LearnedFleet([d.model for d in learned], [d.followers for d in learned])) if learned else None
    platoons = [Platoon(d.leader, d._followers(fleet if d.model is not None else WreckStop(d.law())))
                for d in drives]
    return simulate_platoons(platoons, step_length=dt, seed=seed, on_collision="record")
