"""What a SUMO run returns: every vehicle's motion on the step grid and the collisions SUMO reported.

The one result type of every rollout in ``sim``: a platoon of the engine
(:func:`sim.sumo.engine.simulate`), a run of the batched harness (:func:`sim.sumo.batch.run_batch`)
and an AV's stretch behind one leader in a SUMO network (:class:`sim.traffic.run.Segment`) are
each a :class:`Trajectory`; a collision onset anywhere is a :class:`Collision`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Collision:
    """A collision onset SUMO reported: ``vehicle`` ran into ``leader`` (the vehicle ahead; ``"leader"`` for a
    platoon's leader) at ``time`` s, at bumper-to-bumper ``gap`` (m, < 0; None in a SUMO network, where SUMO
    drives the vehicles and no gap is kept)."""

    vehicle: str
    leader: str
    time: float
    gap: float | None = None


@dataclass(frozen=True)
class Trajectory:
    """Every vehicle's motion at t_k = k·dt. Follower arrays are (T, n), in platoon order."""

    step_length: float
    time: np.ndarray
    leader_speed: np.ndarray
    leader_accel: np.ndarray  # over the step starting at t_k (the profile's uniform acceleration)
    leader_pos: np.ndarray  # m, SUMO lane position of the front bumper
    follower_names: tuple[str, ...]
    speed: np.ndarray
    accel: np.ndarray
    gap: np.ndarray  # m, bumper-to-bumper to the vehicle ahead
    pos: np.ndarray
    collisions: tuple[Collision, ...] = ()
    timings: dict[str, float] = field(default_factory=dict)  # s: "loop" (wall), "loop_cpu", phases if asked

    def index(self, name: str) -> int:
        try:
            return self.follower_names.index(name)
        except ValueError:
            raise KeyError(f"no follower {name!r} in this trajectory (followers: {self.follower_names})") from None

    def predecessor_speed(self, i: int) -> np.ndarray:
        """Speed (m/s) of the vehicle ahead of follower i."""
        return self.leader_speed if i == 0 else self.speed[:, i - 1]

    def predecessor_accel(self, i: int) -> np.ndarray:
        return self.leader_accel if i == 0 else self.accel[:, i - 1]

    def follower(self, which: int | str) -> "Trajectory":
        """Follower ``which`` (index or name) alone, its predecessor as the leader: what its
        dataset CSV holds (:func:`sim.datasets.recorder.trajectory_csv`). Arrays (T, 1)."""
        i = self.index(which) if isinstance(which, str) else int(which)
        name = self.follower_names[i]
        return Trajectory(
            step_length=self.step_length, time=self.time, leader_speed=self.predecessor_speed(i),
            leader_accel=self.predecessor_accel(i), leader_pos=self.leader_pos if i == 0 else self.pos[:, i - 1],
            follower_names=(name,), speed=self.speed[:, i : i + 1], accel=self.accel[:, i : i + 1],
            gap=self.gap[:, i : i + 1], pos=self.pos[:, i : i + 1],
            collisions=tuple(c for c in self.collisions if c.vehicle == name))
