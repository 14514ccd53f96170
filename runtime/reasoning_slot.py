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
from runtime.records import ReasonEvent, TickRecord, rounded_waypoints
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

    def run(self, rec: TickRecord, plan, next_slot: float) -> None:
        """This tick's reasoning, after its control is published. plan: the tick's
        PlanResult (None: not planned); next_slot: s on the clock, when the next tick is due."""
        r = self.reasoner
        if plan is not None:
            self._on_plan(rec, plan)
        if rec.missed or rec.over_budget:
            rec.reason_note = "deadline missed: no reasoning" if rec.missed else \
                "over the memory budget: no reasoning"
        else:
            if not r.active and self._pending and plan is not None:
                r.start(self.planner, rec.tick, rec.t_start, self._pending)
                rec.events.append(ReasonEvent(ReasonEventKind.START, rec.tick, self._pending))
                self._pending = None
            while r.active and self._step(rec, next_slot):
                pass
        rec.reason_tokens = r.n_tokens if r.active else 0

    def _on_plan(self, rec: TickRecord, plan) -> None:
        """A new instruction aborts the answer in flight and starts one; otherwise one
        starts every `every` ticks."""
        if plan.reset == RESET_INSTRUCTION:
            if self.reasoner.active:
                self.reasoner.abort()
                rec.events.append(ReasonEvent(ReasonEventKind.ABORT, rec.tick, INSTRUCTION_CHANGED))
            self._pending = INSTRUCTION_CHANGED
        elif rec.tick % self.every == 0 and self._pending is None:    # every >= 1 (profile)
            self._pending = f"every {self.every} ticks"

    def _step(self, rec: TickRecord, next_slot: float) -> bool:
        """One step if it fits; False when the tick's reasoning is over."""
        r = self.reasoner
        d = decide(self.clock(), next_slot, self.costs, r.state)
        rec.reason_note = d.reason
        if not d.run:
            return False
        t0 = self.clock()
        try:
            done = r.step()
        except Exception as e:
            r.abort()
            rec.events.append(ReasonEvent(ReasonEventKind.FAULT, rec.tick, f"{type(e).__name__}: {e}"))
            return False
        t1 = self.clock()
        self.costs.observe(d.step, t1 - t0)
        r.compute_s += t1 - t0
        rec.reason_steps += 1
        rec.reason_ms += (t1 - t0) * 1e3
        rec.spans.append((Span.reason(d.step), t0, t1))
        if done:
            rec.events.append(self._answer_event(rec.tick))
        return True

    def _answer_event(self, tick: int) -> ReasonEvent:
        r = self.reasoner
        ids = r.answer_ids()
        text = self.tok.decode(ids)
        wp = parse_waypoints(text)
        return ReasonEvent(ReasonEventKind.ANSWER, tick, r.why, text=text, tokens=len(ids),
                           waypoints=None if wp is None else rounded_waypoints(wp),
                           ticks=tick - r.started_tick + 1, compute_ms=r.compute_s * 1e3)
