"""Actuation: the control each tick publishes. No torch.

A plan gives the PID controller's control. A bad frame holds the last planned control,
or gives SAFE_STOP when there is none (the first frame, after a stop) or after
MAX_BAD_FRAMES bad frames in a row. A good frame whose planning failed gives SAFE_STOP.
After a SAFE_STOP nothing is held until a new plan, and the controller restarts (its PID
windows are stale).
"""
from __future__ import annotations

from typing import Callable

from edge.contract import TickAction
from edge.control import SAFE_STOP, Controller, Controls
from runtime.intake import MAX_BAD_FRAMES
from runtime.records import Published


class Actuation:
    """Publishes one control a tick to `actuator` (when given) and returns it."""

    def __init__(self, actuator: Callable[[Controls], None] | None = None):
        self.actuator = actuator
        self.controller = Controller()
        self._bad_streak = 0
        self._last: Controls | None = None    # last planned control (held on a bad frame)
        self._stopped = True                  # controller state is stale (start, safe stop)

    def reset(self) -> None:
        """Before the first tick: a fresh controller."""
        self.controller.reset()

    def publish(self, frame, plan) -> Published:
        """frame: the tick's (None: bad or late); plan: its PlanResult (None: not planned)."""
        controls, action = self._choose(frame, plan)
        if action == TickAction.SAFE_STOP:         # nothing to hold until a new plan
            self._stopped = True
            self._last = None
        if self.actuator is not None:
            self.actuator(controls)
        return Published(controls, action)

    def _choose(self, frame, plan) -> tuple[Controls, TickAction]:
        if plan is not None:
            if self._stopped:                      # stale PID windows after a stop
                self.controller.reset()
                self._stopped = False
            self._last = self.controller.step(plan.waypoints, float(frame.speed))
            self._bad_streak = 0
            return self._last, TickAction.PLAN
        if frame is not None:                      # a good frame, a planning stage failed
            return SAFE_STOP, TickAction.SAFE_STOP
        self._bad_streak += 1                      # a bad frame
        if self._bad_streak >= MAX_BAD_FRAMES or self._last is None:
            return SAFE_STOP, TickAction.SAFE_STOP
        return self._last, TickAction.HOLD
