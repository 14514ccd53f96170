"""The reasoning slot: answers in the slack after planning. No torch.

An answer starts on the first planned tick, every `reasoning_every_ticks` ticks after it
(when none is in flight) and when the instruction changes (the one in flight is aborted).
Its steps (runtime.driver.Reasoner: one prefill, then one token a step) run while
`runtime.scheduler.decide` says the next fits before the next tick's slot; a tick that
missed its deadline or is over the memory budget runs none. A step that raises aborts the
answer (a FAULT event); planning never waits on reasoning.
"""
from __future__ import annotations

from typing import Callable

from edge.answer import parse_waypoints
from edge.contract import ReasonEventKind, Span
from edge.history import RESET_INSTRUCTION
from runtime.records import ReasonEvent, SlotResult, rounded_waypoints
from runtime.scheduler import CostModel, decide

INSTRUCTION_CHANGED = "instruction changed"


class ReasoningSlot:
    """One answer at a time over `reasoner`, fed from `planner`'s context; `costs` learns
    each step's time (s) on `clock`."""

    def __init__(self, reasoner, planner, tokenizer, costs: CostModel, every: int,
                 clock: Callable[[], float]):
        self.reasoner, self.planner, self.tok = reasoner, planner, tokenizer
        self.costs, self.every, self.clock = costs, every, clock
        self._pending: str | None = "first tick"     # why the next answer should start

    def warm_up(self, measure: bool) -> None:
        """Run the reasoning stage at its largest shapes; measure: its step times seed the
        cost model (the loop measures the last of its warm-up passes)."""
        self.reasoner.warm_up(self.costs.observe if measure else (lambda kind, s: None),
                              self.clock)

    def run(self, tick: int, plan, blocked: str | None,
            next_slot: float) -> SlotResult:
        """This tick's reasoning, after its control is published. tick: the tick's
        number; plan: its PlanResult (None: not planned); blocked: why it may run no step
        (a missed deadline, over the memory budget) or None; next_slot: s on the clock,
        when the next tick is due."""
        r, work = self.reasoner, _Work(tick)
        if plan is not None:
            self._on_plan(work, plan)
        if blocked:
            work.note = blocked
        else:
            if not r.active and self._pending and plan is not None:
                r.start(self.planner, tick, self._pending)
                work.events.append(ReasonEvent(ReasonEventKind.START, tick, self._pending))
                self._pending = None
            while r.active and self._step(work, next_slot):
                pass
        return SlotResult(tuple(work.events), work.steps, work.ms,
                          r.n_tokens if r.active else 0, work.note, tuple(work.spans))

    def _on_plan(self, work: "_Work", plan) -> None:
        """A new instruction aborts the answer in flight and starts one; otherwise one
        starts every `every` ticks."""
        if plan.reset == RESET_INSTRUCTION:
            if self.reasoner.active:
                self.reasoner.abort()
                work.events.append(ReasonEvent(ReasonEventKind.ABORT, work.tick, INSTRUCTION_CHANGED))
            self._pending = INSTRUCTION_CHANGED
        elif work.tick % self.every == 0 and self._pending is None:    # every >= 1 (profile)
            self._pending = f"every {self.every} ticks"

    def _step(self, work: "_Work", next_slot: float) -> bool:
        """One step if it fits; False when the tick's reasoning is over."""
        r = self.reasoner
        d = decide(self.clock(), next_slot, self.costs, r.state)
        work.note = d.reason
        if not d.run:
            return False
        t0 = self.clock()
        try:
            done = r.step()
        except Exception as e:
            r.abort()
            work.events.append(ReasonEvent(ReasonEventKind.FAULT, work.tick, f"{type(e).__name__}: {e}"))
            return False
        t1 = self.clock()
        self.costs.observe(d.step, t1 - t0)
        r.compute_s += t1 - t0
        work.steps += 1
        work.ms += (t1 - t0) * 1e3
        work.spans.append((Span.reason(d.step), t0, t1))
        if done:
            work.events.append(self._answer_event(work.tick))
        return True

    def _answer_event(self, tick: int) -> ReasonEvent:
        r = self.reasoner
        ids = r.answer_ids()
        text = self.tok.decode(ids)
        wp = parse_waypoints(text)
        return ReasonEvent(ReasonEventKind.ANSWER, tick, r.why, text=text, tokens=len(ids),
                           waypoints=None if wp is None else rounded_waypoints(wp),
                           ticks=tick - r.started_tick + 1, compute_ms=r.compute_s * 1e3)


class _Work:
    """One tick's reasoning while it runs; frozen into a SlotResult at its end."""

    def __init__(self, tick: int):
        self.tick, self.events, self.spans = tick, [], []
        self.steps, self.ms, self.note = 0, 0.0, ""
