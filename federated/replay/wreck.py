"""A collided follower stops: the wrapper every replay run drives through."""
from __future__ import annotations

import numpy as np


class WreckStop:
    """Wraps a controller: a follower whose gap has gone negative (it collided) stops dead.

    SUMO reports the collision and, with every safety check off, would let the follower
    drive on through its leader and off the end of the road, which ends the run with an
    error instead of a result. A collided vehicle is a wreck: from the step after the
    collision it stands still (speed 0) for the rest of the run. Followers behind it
    must brake for it or collide in turn.
    """

    def __init__(self, controller):
        self.controller = controller
        self.wrecked: np.ndarray | None = None
        self._any_wreck = False
        self._accel: np.ndarray | None = None  # set only once a follower is wrecked

    @property
    def accel(self):
        """Acceleration over the last step: the inner controller's until a wreck."""
        return self._accel if self._any_wreck else getattr(self.controller, "accel", None)

    def reset(self, state) -> None:
        self.controller.reset(state)
        self.wrecked = np.zeros(state.speed.shape, dtype=bool)
        self._any_wreck = False
        self._accel = None

    def command(self, state, dt: float) -> np.ndarray:
        speed = self.controller.command(state, dt)
        if not self._any_wreck and state.gap.min() >= 0.0:  # the hot path: one reduction a step
            return speed
        speed = np.asarray(speed, dtype=float)
        accel = getattr(self.controller, "accel", None)
        if accel is None or np.shape(accel) != speed.shape:
            accel = (speed - state.speed) / dt
        np.logical_or(self.wrecked, state.gap < 0.0, out=self.wrecked)
        self._any_wreck = True
        self._accel = np.where(self.wrecked, -np.asarray(state.speed) / dt, accel)
        return np.where(self.wrecked, 0.0, speed)

    def equilibrium_gap(self, speed):
        return self.controller.equilibrium_gap(speed)
