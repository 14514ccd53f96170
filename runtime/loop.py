"""The real-time loop: one implementation serves `run`, the profiler and the tests. No torch.

`Loop.tick()` composes the parts, each of which returns a frozen result (runtime.records):
wait for the tick's slot; take a frame (runtime.intake.FrameIntake -> FrameResult:
validated once, late frames, the sensor's timeline); plan (runtime.driver's Planner ->
PlanResult); publish a control (runtime.actuation.Actuation -> Published: plan, hold or
SAFE_STOP); then reasoning steps in the slack (runtime.reasoning_slot.ReasoningSlot ->
SlotResult, through `runtime.scheduler.decide`). Every tick publishes a control and
composes one frozen TickRecord from those results; the loop's Summary (runtime.summary)
folds it in, then the observers see it.

Faults never end the loop: a bad frame holds the last control (SAFE_STOP when there is
none, or after MAX_BAD_FRAMES in a row); a planning stage that raises gives SAFE_STOP
for that tick and a fresh history next tick; a reasoning stage that raises aborts the
answer; a tick whose planning ends past its deadline is a miss and runs no reasoning.
With `frame_feed` the source is read on its own thread and a frame that has not arrived
when planning must start is a late frame (a bad frame: held or SAFE_STOP, on time; the
wait is runtime.scheduler.frame_wait_until over the recent plan costs).
An observer that raises (a full disk under --log, a closed stdout) is a counted warning
(`Summary.observer_faults`): the control is published first, and the loop goes on. Through
the feed, start() waits for the first frame only `first_frame_wait_s`; `request_stop` (a
signal handler) ends run() after the tick in progress.
docs/hardening.md lists every fault and what the loop does with it.

`build_loop(bundle, profile, stages, source, tokenizer, options)` is how `run`, `profile`
and the benchmarks build it.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from typing import Callable, Iterable

import numpy as np

from edge.config import HistoryConfig, ModelConfig
from edge.sensors import Frame, Preprocessor
from runtime.actuation import Actuation
from runtime.driver import Planner, PlanResult, Reasoner
from runtime.intake import FIRST_FRAME_WAIT_S, FrameIntake
from runtime.memory import MB, MemoryNeed, RssTracker, check_budget, release_free_heap, rss_mb
from runtime.reasoning_slot import ReasoningSlot
from runtime.records import STAGE, SlotResult, StartReport, TickRecord, joined
from runtime.scheduler import PLAN, CostModel, frame_wait_until, plan_costs
from runtime.summary import Summary


@dataclass(frozen=True)
class LoopOptions:
    """How a loop runs, beyond its profile and bundle. The defaults are `run`'s but for
    frame_feed, which waits in real time: leave it off with a FakeClock."""
    reasoning: bool = True                  # False: plan only (--no-reasoning)
    frame_feed: bool = False                # read the source on a thread (runtime.feed)
    observers: tuple[Callable, ...] = ()    # called with each TickRecord (log, status, profiler)
    actuator: Callable | None = None        # called with each tick's Controls
    clock: Callable[[], float] = time.perf_counter     # s
    sleep: Callable[[float], None] = time.sleep        # s
    rss: Callable[[], float] = rss_mb       # the resident set, MB
    history: HistoryConfig | None = None    # the model config's unless given
    preprocess: Callable | None = None      # (frame, rng) -> encoder inputs; a Preprocessor
                                            # with the profile's threads unless given
    first_frame_wait_s: float = FIRST_FRAME_WAIT_S


def observer_name(fn: Callable) -> str:
    """How the summary names an observer: its `observer_name`, else its function or class."""
    return (getattr(fn, "observer_name", None) or getattr(fn, "__name__", None)
            or type(fn).__name__)


class Observers:
    """The callables that see each TickRecord. One that raises (a full disk under --log,
    a closed stdout) is counted (`faults`, its first error in `errors`) and noted on the
    next tick's warning; it never ends the tick or the loop: the control is already
    published."""

    def __init__(self, fns: Iterable[Callable]):
        self.fns = list(fns)
        self.faults = 0
        self.errors: dict[str, str] = {}    # observer -> its first error (one line)
        self._note: str | None = None       # an observer's first failure, for the next tick

    def add(self, fn: Callable) -> None:
        self.fns.append(fn)

    def take_note(self) -> str | None:
        """Last tick's first failure, once: this tick's warning (seen by the log)."""
        note, self._note = self._note, None
        return note

    def notify(self, rec: TickRecord) -> None:
        for fn in self.fns:
            try:
                fn(rec)
            except Exception as e:
                self._failed(fn, rec, e)

    def _failed(self, fn: Callable, rec: TickRecord, e: Exception) -> None:
        name = observer_name(fn)
        self.faults += 1
        if name not in self.errors:
            msg = f"{type(e).__name__}: {e}".splitlines()[0]
            self.errors[name] = msg
            self._note = f"observer {name} failed at tick {rec.tick}: {msg}"


def _preprocessor(profile, cfg) -> Preprocessor:
    """Two threads when the profile runs two intra-op threads and the host has two cores
    (5.5 -> 3.1 ms a frame, 2-core host)."""
    two = profile.runtime.intra_op_threads >= 2 and (os.cpu_count() or 1) >= 2
    return Preprocessor(cfg.vision, threads=2 if two else 1)


class Loop:
    """Tick at the profile's rate: plan first, always; reason in the slack.

    stages: BundleStages or anything with its interface (FakeStages, FaultyStages). source:
    an iterable of Frames. profile: a runtime.profiles.Profile (its `loop` settings).
    weight_bytes: the stage files' size, for the memory need. close() ends the frame
    reader and the preprocessing threads the loop started.
    """

    def __init__(self, stages, source: Iterable[Frame], profile, *, cfg: ModelConfig,
                 tokenizer, embeddings: np.ndarray, weight_bytes: int = 0,
                 options: LoopOptions = LoopOptions()):
        o = self.options = options
        ls = profile.loop
        self.stages = stages
        self.clock, self.sleep, self.reasoning = o.clock, o.sleep, o.reasoning
        self.period_s = 1.0 / ls.tick_hz
        self.deadline_ms = ls.planning_deadline_ms_p99
        self.budget_mb = ls.memory_budget_mb
        self.weight_bytes = weight_bytes
        self.summary = Summary()
        self.memory = RssTracker(o.rss)
        self._own_preprocess = o.preprocess is None
        self.planner = Planner(stages, cfg, tokenizer, embeddings, history=o.history,
                               clock=o.clock, preprocess=o.preprocess or _preprocessor(profile, cfg))
        self.reasoner = Reasoner(stages, cfg, tokenizer, embeddings)
        self.intake = FrameIntake(source, o.clock, deadline_ms=self.deadline_ms,
                                  feed=o.frame_feed, restart=self.planner.invalidate,
                                  first_frame_wait_s=o.first_frame_wait_s)
        self.actuation = Actuation(o.actuator)
        self.plan_costs = plan_costs()                         # frame to control, s
        self.costs = CostModel(rel_margin=ls.safety_margin)    # reasoning steps, s
        self.slot = ReasoningSlot(self.reasoner, self.planner, tokenizer, self.costs,
                                  ls.reasoning_every_ticks, o.clock)
        self.observers = Observers(o.observers)
        self._started = False
        self._n = 0                         # the next tick's number
        self._slot = self._t0 = 0.0         # s: the next tick's slot, the first tick's
        self._stop_why: str | None = None   # set by request_stop (a signal handler)

    def add_observer(self, fn: Callable[[TickRecord], None]) -> None:
        self.observers.add(fn)

    def request_stop(self, why: str) -> None:
        """End run() before its next tick (the tick in progress completes: its control is
        published and every observer sees it). Safe to call from a signal handler."""
        self._stop_why = why

    def memory_need(self) -> MemoryNeed:
        """Weights (stage files) + both KV caches + the loop's buffers + the token table
        (whole: runtime.bundle reads it into memory, no longer maps it)."""
        return MemoryNeed(self.weight_bytes / MB,
                          (self.planner.cache.nbytes + self.reasoner.cache.nbytes) / MB,
                          (self.planner.buffer_bytes + self.reasoner.buffer_bytes) / MB,
                          self.planner.embeddings.nbytes / MB)

    def start(self, check_memory: bool = True) -> StartReport:
        """Warm up at the largest shapes (twice, then once more to seed the step-cost
        model), fetch the first frame, then hold the resident set to the budget
        (MemoryBudgetError) and start the clock."""
        need = self.memory_need()
        t0 = self.clock()
        self.intake.prefetch()                     # the first read overlaps the warm-up
        for _ in range(2):
            t_plan = self.clock()
            self.planner.warm_up()
            self.plan_costs.seed(PLAN, self.clock() - t_plan)   # the first tick replaces it
            self.slot.warm_up(measure=False)
        self.slot.warm_up(measure=True)
        first_frame = self.intake.prime(
            lambda f: self.planner.preprocess(f, np.random.default_rng(0)))  # planner's rng untouched
        warm_s = self.clock() - t0
        release_free_heap()                        # what loading and warm-up freed
        after = self.memory.start()
        if check_memory:
            check_budget(after, self.budget_mb, need)
        self.actuation.reset()
        self._started = True
        self._t0 = self._slot = self.clock()
        return StartReport(need, after, self.budget_mb, warm_s, first_frame)

    # --- one tick -----------------------------------------------------------------------

    def tick(self) -> TickRecord | None:
        """One tick; None when the source has no more frames."""
        if not self._started:
            raise RuntimeError("Loop.start() must run before the first tick")
        n, t_sched, t_start = self._n, *self._wait_for_slot()
        plan_s = self.plan_costs.predict(PLAN)
        got = self.intake.take(frame_wait_until(t_sched, t_start, self.deadline_ms / 1e3,
                                                self.period_s, plan_s), plan_s)
        if got.end:
            return None
        t_frame = self.clock()
        plan, fault = self._plan(got.frame) if got.frame is not None else (None, None)
        out = self.actuation.publish(got.frame, plan)
        t_end = self.clock()
        self.intake.prefetch()                     # the next frame is read in the slack
        if plan is not None:
            self.plan_costs.observe(PLAN, t_end - t_frame)
        latency_ms, rss = (t_end - t_sched) * 1e3, self.memory.tick()
        missed, over = latency_ms > self.deadline_ms, rss > self.budget_mb
        next_slot = t_sched + self.period_s
        blocked = ("deadline missed: no reasoning" if missed else
                   "over the memory budget: no reasoning" if over else None)
        why = self.slot.run(n, plan, blocked, next_slot) if self.reasoning else SlotResult()
        skipped = self._advance(next_slot)
        rec = TickRecord(
            tick=n, t_sched=t_sched, t_start=t_start, late_ms=max(0.0, (t_start - t_sched) * 1e3),
            planning_ms=(t_end - t_start) * 1e3, latency_ms=latency_ms,
            deadline_ms=self.deadline_ms, missed=missed, action=out.action,
            fault=got.fault or fault, warning=joined(got.warning, plan and plan.note,
                                                     self.observers.take_note()),
            controls=out.controls, rss_mb=rss, over_budget=over, skipped_slots=skipped,
            fault_kind=got.kind or (STAGE if fault else None),
            reason_steps=why.steps, reason_ms=why.ms, reason_tokens=why.tokens,
            reason_note=why.note, events=why.events,
            spans=(tuple(plan.spans) if plan else ()) + why.spans, **_plan_fields(got.frame, plan))
        self._finish(rec)
        return rec

    def tick_now(self) -> TickRecord | None:
        """One tick whose slot starts now: for a caller that is its own clock (a served
        request, runtime.serve), with the reasoning slack of one period after it."""
        self._slot = self.clock()
        return self.tick()

    def _wait_for_slot(self) -> tuple[float, float]:
        """(the tick's slot, when it started), s on the clock."""
        slot = self._slot
        now = self.clock()
        if now < slot:
            self.sleep(slot - now)
        return slot, self.clock()

    def _plan(self, frame: Frame) -> tuple[PlanResult | None, str | None]:
        """(the plan, None), or (None, the stage fault) with a fresh history next tick."""
        try:
            plan = self.planner.plan_tick(frame)
        except Exception as e:
            self.planner.invalidate()
            return None, f"stage: {type(e).__name__}: {e}"
        self.intake.planned(frame)
        return plan, None

    def _advance(self, next_slot: float) -> int:
        """Move to the next tick's slot; returns the whole slots that passed unused."""
        now, skipped = self.clock(), 0
        if now > next_slot + self.period_s:        # whole slots passed: start at the latest
            skipped = int((now - next_slot) // self.period_s)
            next_slot += skipped * self.period_s
        self._slot = next_slot
        self._n += 1
        return skipped

    def _finish(self, rec: TickRecord) -> None:
        """The summary folds the record in; the run's own facts beside it; the observers."""
        self.summary.add(rec)
        self.summary.peak_rss_mb = self.memory.peak_mb
        self.summary.rss_growth_mb = self.memory.growth_mb
        self.summary.wall_s = self.clock() - self._t0
        self.observers.notify(rec)
        if self.observers.faults != self.summary.observer_faults:   # rare: no copy a tick
            self.summary.observer_faults = self.observers.faults
            self.summary.observer_errors = dict(self.observers.errors)

    def close(self) -> None:
        """Let the frame reader go (with frame_feed); the loop takes no more frames."""
        self.intake.close()
        if self._own_preprocess:
            self.planner.preprocess.close()

    # --- many ticks ---------------------------------------------------------------------

    def run(self, ticks: int | None = None, seconds: float | None = None) -> Summary:
        """Tick until `ticks` ticks, `seconds` s, or the end of the source; start() first
        if it has not run. Returns the summary (also `self.summary`, e.g. after Ctrl-C)."""
        if not self._started:
            self.start()
        n = 0
        while ticks is None or n < ticks:
            if self._stop_why is not None:
                self.summary.stopped_by = self._stop_why
                break
            if seconds is not None and self.clock() - self._t0 >= seconds:
                break
            if self.tick() is None:
                break
            n += 1
        return self.summary


def _plan_fields(frame, plan) -> dict:
    """The TickRecord fields a plan fills (none without one); stage_ms: its spans, ms."""
    if plan is None:
        return {}
    stage_ms: dict[str, float] = {}
    for name, a, b in plan.spans:
        stage_ms[name] = stage_ms.get(name, 0.0) + (b - a) * 1e3
    return {"waypoints": plan.waypoints, "p_end": plan.p_end, "frame_index": plan.frame_index,
            "speed": float(frame.speed), "reset": plan.reset, "attended": plan.attended,
            "stage_ms": stage_ms}


MAX_TICKS = 10**9           # run --ticks: ~3 years at 10 Hz; past it is a mistake
MAX_SECONDS = 1e8           # run --seconds: ~3 years


def stop_problem(ticks: int | None, seconds: float | None) -> str | None:
    """The problem with a run's --ticks / --seconds, or None. NaN compares false with
    everything, so each bound is written as `lo <= x <= hi` (a NaN fails it): `--seconds
    nan` ran for ever."""
    if ticks is not None and not 1 <= ticks <= MAX_TICKS:
        return f"--ticks must be in 1..{MAX_TICKS}, got {ticks}"
    if seconds is not None and not 0 < seconds <= MAX_SECONDS:
        return f"--seconds must be a finite number in (0, {MAX_SECONDS:g}], got {seconds}"
    return None


MODEL_HZ = 10.0             # the rate the model's history is defined at (MODEL_SPEC 5)


def history_at(history: HistoryConfig, tick_hz: float) -> HistoryConfig:
    """The model's history rules at another tick rate, the same in seconds: the LLM sees
    a frame every stride / 10 Hz = 0.4 s (every 2nd frame at 5 Hz) and a history holds
    max_frames / 10 Hz = 40 s. The heads were trained on those spacings."""
    if abs(tick_hz - MODEL_HZ) < 1e-9:
        return history
    scale = tick_hz / MODEL_HZ
    stride = max(1, round(history.stride * scale))
    return replace(history, stride=stride,
                   max_frames=max(stride, round(history.max_frames * scale)))


def build_loop(bundle, profile, stages, source: Iterable[Frame], tokenizer,
               options: LoopOptions = LoopOptions()) -> Loop:
    """The loop over a verified bundle (runtime.bundle.Bundle: its model config, token
    table and stage weights' size), its stage backend (runtime.stages.BundleStages, or any
    object with that interface), a frame source and the bundle's tokenizer. `run`,
    `profile` and bench/compare.py build theirs here, so they cannot drift apart. The
    history follows the profile's tick rate (history_at) unless the options give one."""
    if options.history is None:
        options = replace(options, history=history_at(bundle.config.history, profile.loop.tick_hz))
    return Loop(stages, source, profile, cfg=bundle.config, tokenizer=tokenizer,
                embeddings=bundle.embeddings, weight_bytes=bundle.weight_bytes, options=options)
