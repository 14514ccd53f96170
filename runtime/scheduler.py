"""When to run a reasoning step, and how long a tick may wait for its frame: pure
decisions over (clock, measured costs, state).

Planning owns the start of every tick. Reasoning steps (one prefill, then one token per
decode step) run only in the slack after planning: a step starts only when its predicted
cost ends it before the next tick's planning must start. The prediction is a high
percentile (by default the maximum) of recently measured step times, inflated by a
relative margin plus a fixed margin, so a step measured once at 8 ms is not tried with
8.5 ms left.

The same CostModel, over the kind PLAN (frame to published control), says how long a tick
may wait for a frame that has not arrived (`frame_wait_until`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.contract import ReasonPhase

STEP_KINDS = (ReasonPhase.PREFILL, ReasonPhase.DECODE)
PLAN = "plan"                     # CostModel kind: a tick's frame-to-control time
PLAN_WINDOW = 32                  # recent plans the late-frame wait looks at
PLAN_MARGIN = (0.2, 0.002)        # a late-frame wait keeps max(recent plan s) * 1.2 + 2 ms
FRAME_WAIT_MIN = 0.1              # of the period: a tick that cannot meet its deadline anyway
                                  # (it started late) still waits this long for its frame


class CostModel:
    """Measured step costs (s) in a fixed ring per kind (the reasoning steps by default);
    predicts a step's cost.

    quantile 1.0 (the default) predicts from the slowest step in the window: one slow
    step keeps predictions high until `window` faster ones have replaced it.
    """

    def __init__(self, window: int = 64, quantile: float = 1.0, rel_margin: float = 0.2,
                 margin_s: float = 0.002, kinds: tuple[str, ...] = STEP_KINDS):
        self.quantile, self.rel_margin, self.margin_s = quantile, rel_margin, margin_s
        self._ring = {k: np.zeros(window) for k in kinds}   # (window,) seconds
        self._count = {k: 0 for k in kinds}
        self._seeded = {k: False for k in kinds}

    def observe(self, kind: str, seconds: float) -> None:
        ring = self._ring[kind]
        ring[self._count[kind] % len(ring)] = seconds
        self._count[kind] += 1

    def seed(self, kind: str, seconds: float) -> None:
        """A provisional cost (the warm-up's, at the largest shapes): predicted from until
        the first observe() of the kind replaces it."""
        if self._count[kind] == 0:
            self._ring[kind][0] = seconds
            self._seeded[kind] = True

    def predict(self, kind: str) -> float:
        """Predicted cost of one step (s): inf until the kind has been measured once."""
        n = min(self._count[kind], len(self._ring[kind])) or int(self._seeded[kind])
        if n == 0:
            return math.inf
        held = self._ring[kind][:n]
        high = float(held.max() if self.quantile >= 1.0 else np.quantile(held, self.quantile))
        return high * (1.0 + self.rel_margin) + self.margin_s


def plan_costs() -> CostModel:
    """The frame-to-control cost model the late-frame wait reads (kind PLAN)."""
    rel, fixed = PLAN_MARGIN
    return CostModel(window=PLAN_WINDOW, rel_margin=rel, margin_s=fixed, kinds=(PLAN,))


def frame_wait_until(t_sched: float, t_start: float, deadline_s: float, period_s: float,
                     plan_s: float) -> float:
    """Until when (s, clock) a tick may wait for its frame: planning, at its recent worst
    (plan_s), must still meet the deadline; a tick already too late for that waits a
    little (FRAME_WAIT_MIN of the period: a plan, even late, beats holding one more)."""
    return max(t_sched + deadline_s - plan_s, t_start + FRAME_WAIT_MIN * period_s)


@dataclass(frozen=True)
class ReasonState:
    """Where the current answer stands."""
    phase: ReasonPhase = ReasonPhase.IDLE
    tokens: int = 0                 # generated so far in this answer
    max_tokens: int = 0


@dataclass(frozen=True)
class Decision:
    run: bool
    step: ReasonPhase | None        # the step to run (PREFILL, DECODE) or None
    reason: str                     # why, one line


def decide(now_s: float, next_plan_at_s: float, costs: CostModel,
           state: ReasonState) -> Decision:
    """Run one reasoning step now, or not. Pure: reads the clock value, the costs, the state.

    next_plan_at_s is when the next tick's planning must start; a step runs only if
    now + predicted cost <= that time.
    """
    if state.phase == ReasonPhase.IDLE:
        return Decision(False, None, "no answer in progress")
    if state.phase == ReasonPhase.DECODE and state.tokens >= state.max_tokens:
        return Decision(False, None, "answer complete")
    kind = ReasonPhase(state.phase)
    slack = next_plan_at_s - now_s
    cost = costs.predict(kind)
    if cost == math.inf:
        return Decision(False, kind, f"{kind} cost not measured yet")
    if now_s + cost <= next_plan_at_s:
        return Decision(True, kind, f"{kind} fits: {cost * 1e3:.1f} ms of {slack * 1e3:.1f} ms")
    return Decision(False, kind, f"{kind} needs {cost * 1e3:.1f} ms, "
                                 f"{max(slack, 0) * 1e3:.1f} ms left")
